# The paper's ETH-UCY experiment (Kedia, Dan & Choudhury, IROS 2023), leave one scene out, sized for ~25 min on
# 2 shared CPU cores for all five scenes (measured 23.7 min). Every field can be overridden: `python recipes/eth_ucy_game.py --data D mle.epochs=8`.
data: ""                     # the ETH-UCY folder (--data), with <scene>/{train,val,test}/*.txt
scenes: [eth, hotel, univ, zara1, zara2]  # held-out scenes, one pipeline each (--scene picks one)
seeds: [0]                   # one pipeline per seed (model init, minibatch order, augmentation); --seed / --seeds
out: runs/eth_ucy_game       # run folder: per-seed, per-scene checkpoints and results, plots, logger runs (--out)
num_threads: 1               # torch intra-op threads (1 is fastest on a shared 2-core machine)
stage_workers: -1            # side processes for the stages that wait on nothing running (the Cost-Planner, ablation games
                             #   beside the game): -1 one per num_threads CPUs left free, 0 none (same values)
progress_bar: true           # tqdm bars for every training stage
retrain: false               # a stage trained under other settings, data or code: refused naming the field, or (true) retrained
ablations: []                # extra games from the same Nom/MLE init; "released" = the released code's sign
scene_overrides: {}          # held-out scene -> [section.field=value, ...] its pipeline trains under instead, e.g. the
                             #   choice of recipes/eth_ucy_select.py: {eth: [mle.loss=mse, windows.jitter=0.05]}

windows:
  max_neighbors: 16          # humans per val / test window, nearest to the robot first
  train_max_neighbors: 4     # in training windows: every human of a window is forecast, so this sets the cost
  rotation: true             # a random rotation per training window and minibatch (Trajectron++ augmentation)
  jitter: 0.02               # training histories get N(0, s^2) noise per position, s ~ U(0, jitter) per window (m)
  max_windows: 0             # keep this many random windows per split (0 = all)

model:                       # TrajectronConfig (history 8, horizon 12, dt 0.4 are the benchmark's)
  history_hidden: 32         # Trajectron++ enc_rnn_dim_history
  edge_hidden: 32            # Trajectron++ enc_rnn_dim_edge
  decoder_hidden: 128        # Trajectron++ dec_rnn_dim
  attention_radius: 3.0      # Trajectron++ PEDESTRIAN-PEDESTRIAN radius (m)
  modes: 1                   # K futures per pedestrian (Trajectron++'s discrete latent, enumerated; 20: best-of-20);
                             # K > 1 needs mle.loss: mixture_nll

cost:                        # CHOMP cost (Eq. 7) and collision test, in training and evaluation
  radius_sum: 0.6            # two pedestrian radii (m), as the robot + human of CrowdNav
  epsilon: 0.2               # width of the quadratic margin (m)
  risk: mean                 # with model.modes > 1, the planners' cost over the modes: mean (expected), cvar or max
  alpha: 0.2                 # cvar's tail mass: the expected cost over the worst 20 % of the mode probability

mle:                         # MLE-Forecaster (Eq. 2)
  epochs: 5                  # ~450 steps of 64 windows (x 5 forecast agents) each; see the recipe's timing notes
  batch_size: 64             # windows (Trajectron++: 256 nodes); more, smaller steps learn faster per CPU second
  lr: 0.002
  scheduler: exponential     # plateau (the released ReduceLROnPlateau), exponential (lr *= lr_decay per epoch) or none
  lr_decay: 0.7              # Trajectron++ decays its lr too (0.9999 per step); ends on a quieter model
  loss: ade                  # ade (mean Euclidean error: its optimum is the point ADE/FDE score), mse (fixed-variance Gaussian), nll
                             # or mixture_nll (model.modes > 1)
  min_steps: 2000            # at least this many steps: univ held out has 1/3 of the windows, so 13 epochs (decay spread)

nom:                         # Nom-Planner (Eq. 3) on the frozen MLE-Forecaster
  epochs: 3
  batch_size: 64
  lr: 0.001
  scheduler: exponential
  lr_decay: 0.7

game:                        # Algorithm 1: alternating Safe-Planner / Adv-Forecaster steps; the Cost-Planner (its
                             # control, no adversary) trains with the same epochs, batch, rates, lambda and schedule
  epochs: 2
  batch_size: 64
  lr: 0.001
  scheduler: none
  lr_decay: 1.0
  planner_lr: ${.lr}         # the Safe-Planner's rate (0: the Adv-Forecaster's best response to the Nom-Planner)
  cost_coeff: 0.1            # lambda, weight of the cost difference (both players; the paper's code: 0.1)
  forecaster_cost_coeff: ${.cost_coeff}  # lambda of the Adv-Forecaster's regret term (the paper: one lambda for both)
  mle_coeff: 1.0             # weight of the likelihood / imitation terms
  mle_loss: ${mle.loss}      # the Adv-Forecaster's likelihood term: the MLE-Forecaster's own
  objective: paper           # paper (forecaster maximises the planner's regret) or released (opposite sign)
  through_planner: true      # the forecaster's gradient flows through the planner's response (false: the plan is data)
  constraint_tolerance: 0.1  # only epochs whose Adv-Forecaster val ADE is within 10 % of the MLE one (K modes: the most likely's)

risk_baselines:              # with model.modes > 1: planners on the frozen MLE modes' risk, no game (else none trained)
  risks: [mean, cvar, max]   # risk_mean (expected cost), risk_cvar (CVaR), risk_max (the worst mode); [] trains none
  cvar_alphas: [0.1, 0.2, 0.5]  # risk_cvar's tail masses; the one the selection rule scores best on val is kept

selection:                   # one val rule picks the epoch of every planner (Nom, Cost, Safe, the ablations' Safe)
  metric: gt_loss            # lowest val gt_loss = the planner's own loss (imitation + lambda * regret) vs the true futures
  nom: shared                # shared (the Nom-Planner by the same rule) or imitation (by its val MSE: the old asymmetric rule)

eval:
  batch_size: 1024           # windows per forward pass (validation and test)
  replay:                    # closed loop among the held-out scene's replayed pedestrians (gtfp.eval.replay); about
                             # 2 min more over the five scenes (estimated: univ's 200 episodes, every policy, ~40 s)
    episodes: 200            # test episodes per scene, a fixed random subset (all when fewer: eth has 7); 0: off
                             # (with it the first seed's plots/<scene>_replay_<planner>.gif, one episode each)
    refine:                  # the refined planners and the constant-velocity baseline, as CrowdNav's eval.refine
      steps: 10              # gradient steps on CHOMP's cost per plan (0: no refined policies)
      step_size: 0.05        # m per unit gradient
      weight: 1.0            # CHOMP term against staying near the learned plan

logger:
  backend: wandb             # wandb (offline; one run per scene and stage, grouped by run folder), csv, tensorboard or none
  project: gtfp

quick:                       # applied by --quick before command-line overrides: a seconds-scale smoke run
  windows.max_windows: 160
  mle.epochs: 1
  mle.min_steps: 0
  nom.epochs: 1
  game.epochs: 1
  mle.batch_size: 32
  nom.batch_size: 32
  game.batch_size: 32
  eval.replay.episodes: 8
