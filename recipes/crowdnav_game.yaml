# The paper's CrowdNav pipeline (Kedia, Dan & Choudhury, IROS 2023) at the README's scale: about 21-22 min on 2 CPU cores alone (BENCHMARKS.md).
# Every field can be overridden on the command line: `python recipes/crowdnav_game.py game.cost_coeff=0.2`.
seeds: [0]                   # one pipeline per seed (model init, minibatch order); --seed / --seeds override
out: runs/crowdnav_game      # run folder: demos cache, per-seed checkpoints, results, plots, offline wandb
num_threads: 1               # torch intra-op threads (1 is fastest on a shared 2-core machine)
stage_workers: -1            # side processes for the stages that wait on nothing running (the Cost-Planner, ablation games
                             #   beside the game): -1 one per num_threads CPUs left free, 0 none (same values)
expert_threads: 0            # threads of SARL's look-ahead in the demonstrations and its closed loop (0: every CPU; same values)
eval_threads: 0              # threads of the evaluation's forecasts and plans, open and closed loop (0: every CPU; same values)
compile: false               # torch.compile the env's ORCA hot path (eager is faster at this scale)
progress_bar: true           # tqdm bars for collection and every training stage
retrain: false               # a stage trained under other settings, data or code: refused naming the field, or (true) retrained
ablations: []                # extra games from the same Nom/MLE init; "released" = the released code's sign

env:                         # gtfp.envs.CrowdNavConfig: any of its fields; the rest keep CrowdNav's defaults
  scenario: circle_crossing  # circle_crossing (the paper's) or square_crossing
  human_num: 5
  robot_visible: false       # the paper's setting: the humans ignore the robot

expert:
  policy: sarl               # sarl (gtfp/assets/sarl_expert.pt), orca, or the path of a SARL checkpoint
  orca_safety_space: 0.15    # extra radius of the ORCA expert (CrowdNav's invisible-robot demonstrator)
  low_precision: false       # bfloat16 SARL look-ahead while collecting (faster, near-ties may flip)

demo:
  episodes: 5000             # demonstration episodes (paper: 5000)
  num_envs: 500              # parallel envs of the collector
  noise: 0.2                 # uniform execution noise per axis, m/s (released data: 0.2)
  seed: 0                    # case and noise stream; every --seeds sees the same data unless per_seed
  split: [0.4, 0.1, 0.5]     # train / val / test fractions of episodes (paper: half to train, half to test)
  split_seed: 0
  keep_failed: false         # keep frames of collided / timed-out episodes (released code: successes only)
  per_seed: false            # true: seed s collects its own episodes (demo.seed + s), so intervals cover the data too

model:
  history: 8                 # Th: observed steps, ending now (2 s)
  horizon: 8                 # Tf: forecast and plan steps (2 s)
  hidden: 64                 # LSTM / attention width of forecaster and planner
  forecaster_robot_context: false  # the forecasters also see the robot's history (the case's shared context)
  modes: 1                   # K futures per human (a Gaussian mixture over trajectories); K > 1 needs mle.loss: mixture_nll

cost:                        # CHOMP cost (Eq. 7) and collision test, in training and evaluation
  radius_sum: ${add:${env.robot_radius},${env.human_radius}}  # robot radius + human radius (m): 0.6
  epsilon: 0.2               # width of the quadratic margin (m)
  risk: mean                 # with model.modes > 1, the planners' cost over the modes: mean (expected), cvar or max
  alpha: 0.2                 # cvar's tail mass: the expected cost over the worst 20 % of the mode probability

mle:                         # MLE-Forecaster (Eq. 2)
  epochs: 10                 # paper: 200; 10 x ~18 s on 2 cores (2.6-3.1 min per run measured)
  batch_size: 128
  lr: 0.001
  scheduler: plateau         # plateau (the released ReduceLROnPlateau), exponential (lr *= lr_decay) or none
  lr_decay: 1.0              # per-epoch factor of the exponential schedule
  loss: mse                  # likelihood term: mse (the released code), nll (with the forecast std), ade or
                             # mixture_nll (model.modes > 1)
  min_steps: 0               # at least this many optimizer steps (0: the epochs alone)

nom:                         # Nom-Planner (Eq. 3) on the frozen MLE-Forecaster
  epochs: 8                  # paper: 200 (its evaluation used epoch 40); ~30 s each (forecasts made once)
  batch_size: 128
  lr: 0.001
  scheduler: plateau
  lr_decay: 1.0

game:                        # Algorithm 1: alternating Safe-Planner / Adv-Forecaster steps; the Cost-Planner (its
                             # control, no adversary) trains with the same epochs, batch, rates, lambda and schedule
  epochs: 4                  # paper: 200 (its evaluation used game epoch 10); ~70 s each
  batch_size: 128
  lr: 0.001
  scheduler: plateau
  lr_decay: 1.0
  planner_lr: ${.lr}         # the Safe-Planner's rate (0: the Adv-Forecaster's best response to the Nom-Planner)
  cost_coeff: 0.1            # lambda, weight of the Safe-Planner's cost difference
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

online:                      # the game played on-policy (DAgger rounds), and the Nom-Planner with the same data
  rounds: 0                  # 0: off (keeps the README's command at its measured 21-22 min); 3 is the measured setting
  num_envs: 100              # training cases each round's rollout drives (never the val / test cases)
  states: 1500               # visited states labelled by the expert's continuation per round
  epochs: 1                  # epochs over the aggregated buffer (demonstrations + every round) per round
  val_episodes: 100          # CrowdNav val cases of the per-round closed-loop check that selects the round

eval:
  closed_loop_episodes: 500  # CrowdNav's fixed test cases (500 = all)
  stress_episodes: 500       # test cases of each stress scenario (gtfp.envs.scenarios; 0 = no stress suite)
  batch_size: 4096           # windows per forward pass in the open-loop matrix
  panels: 3                  # test windows drawn in each of Fig. 4-6
  gif: true                  # animate one closed-loop episode of each planner
  refine:                    # beyond the paper: the planners again with each plan refined against their own forecasts
    steps: 10                # gradient steps on CHOMP's cost per plan (0: no refined policies); chosen on val cases
    step_size: 0.05          # m per unit gradient
    weight: 1.0              # CHOMP term against staying near the learned plan (each human moves a step weight/2 m at most)

logger:
  backend: wandb             # wandb (offline; one run per stage under <out>/seed_<n>/<stage>, grouped), csv, tensorboard or none
  project: gtfp

quick:                       # applied by --quick before command-line overrides: a minute-scale smoke run
  demo.episodes: 60
  demo.num_envs: 60
  mle.epochs: 2
  nom.epochs: 2
  game.epochs: 2
  eval.closed_loop_episodes: 16
  eval.stress_episodes: 4
  eval.panels: 2
