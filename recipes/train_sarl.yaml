# SARL expert from scratch: CrowdNav's train.config schedule (imitation learning, then RL) in parallel envs.
# Every field can be overridden on the command line: `python recipes/train_sarl.py rl.episodes=2000 env.num_envs=32`.
seed: 0                      # torch seed (weights, exploration, replay sampling) and env case streams
run_dir: runs/train_sarl     # checkpoints, final weights, metrics and the offline wandb run
resume: true                 # continue from run_dir/checkpoint.pt when it exists
num_threads: 1               # torch intra-op threads (1 is fastest on a shared 2-core machine)
gamma: 0.9                   # discount per second at v_pref = 1 (policy.config [rl])
momentum: 0.9                # SGD momentum (CrowdNav's optimizer)
memory_capacity: 100000      # FIFO replay memory of (joint state, value target), successes and collisions only
checkpoint_interval: 500     # RL episodes between checkpoints (also written after IL collection and every IL epoch)
val_interval: 1000           # RL episodes between validations (CrowdNav: 1000, starting at episode 0)
val_episodes: 100            # CrowdNav val cases per validation
test_episodes: 500           # final greedy test on CrowdNav's test cases (0 skips it)
progress_bar: true           # tqdm bars per phase

env:
  num_envs: 64               # parallel sub-envs of one batched CrowdNavEnv
  frames_per_env: 8          # env steps per sub-env per collector batch (the update rhythm, see the recipe)
  num_collectors: 1          # collector workers: local > 1 runs a torchrl MultiSyncCollector, ray a RayCollector
  backend: local             # local (this machine's processes) or ray (Ray workers of num_threads CPUs; pip install -e ".[ray]")
  scenario: circle_crossing  # train_val_sim
  human_num: 5
  robot_visible: false       # the invisible setting of the paper

il:
  episodes: 3000             # ORCA demonstrations
  safety_space: 0.15         # demonstrator's extra radius (invisible robot)
  epochs: 50                 # passes over the memory
  lr: 0.01
  batch_size: 100

rl:
  episodes: 10000            # train_episodes
  lr: 0.001
  batch_size: 100
  batches_per_episode: 15    # CrowdNav: 100 per episode; 15 keeps the whole recipe under 30 min on 2 cores
  epsilon_start: 0.5
  epsilon_end: 0.1
  epsilon_decay: 4000        # episodes of linear decay
  target_update_interval: 50 # episodes between target-network syncs
  low_precision_collection: true  # bfloat16 look-ahead while exploring (evaluation stays float32)

logger:
  backend: wandb             # wandb (offline, under run_dir), csv, tensorboard or none
  project: gtfp
