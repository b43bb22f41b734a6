command: charsim eval paper --train runs/models/data/train.parquet --held-out runs/models/data/held.parquet
  --train-minutes 2.0 --workers 1 --seed 0 --threads 1 --out runs/paper_T8
paper:
  quick: false
  n: 1000
  lengths:
  - 10
  - 100
  - 200
  noise: 0.0
  figures: true
  sigma_train:
  - 0.0
  - 0.05
  - 0.1
  - 0.2
  sigma_test:
  - 0.0
  - 0.05
  - 0.1
  - 0.2
  - 0.3
  robust_length: 100
  l_train:
  - 10
  - 50
  - 100
  - 200
  l_test:
  - 10
  - 50
  - 100
  - 200
  - 300
  families:
  - gaussian
  - poisson
  - gamma
  family_lengths:
  - 100
  - 200
  family_l_train: 200
  episodes: 60
  held_out_episodes: 20
  episode_s: 180.0
  density:
  - 200.0
  - 400.0
  workers: 1
  train_minutes: 2.0
  irc_k: 100
  irc_lr: 0.1
  irc_restarts: 1
  vi_k: 100
  vi_samples: 4
  mc_samples: 16
  model_noise: 0.05
  latency_repeats: 20
  online_steps: 1000
  online_budget_s: 10.0
  bins: 10
  seed: 0
train: runs/models/data/train.parquet
held_out: runs/models/data/held.parquet
lstm: (shipped)
ff: (shipped)
policy: (shipped)
data:
  family_gaussian:
    episodes: 60
    held_out_episodes: 20
    seeds:
    - 100
    - 101
    box:
    - 0.0
    - 1.0
  family_poisson:
    episodes: 60
    held_out_episodes: 20
    seeds:
    - 100
    - 101
    box:
    - 0.1
    - 1.0
  family_gamma:
    episodes: 60
    held_out_episodes: 20
    seeds:
    - 100
    - 101
    box:
    - 0.1
    - 1.0
iin_train_base:
  arch: lstm
  hidden: 64
  layers: 1
  length: 200
  length_min: null
  noise: 0.0
  noise_action: null
  loss: ce
  lr: 0.002
  batch: 64
  epochs: 30
  batches_per_epoch: 200
  patience: 6
  val_fraction: 0.1
  val_windows: 1024
  seed: 0
  threads: 1
  max_minutes: null
  grad_clip: 1.0
  relabel: 0.0
  policy: null
  encoder: 0
  supervise: end
  prefix_weight: 0.0
  readout: mean
  policy_inputs: 0
  init: null
  ema: null
  decision_input: false
trained:
  lstm_l100_s0:
    data: train.parquet
    arch: lstm
    epochs_run: 13
    stopped: max_minutes
    val_accuracy: 0.9492915672169044
    wall_time_s: 123.0
    length: 100
    noise: 0.0
  lstm_l100_s0.05:
    data: train.parquet
    arch: lstm
    epochs_run: 13
    stopped: max_minutes
    val_accuracy: 0.9464862868839324
    wall_time_s: 128.0
    length: 100
    noise: 0.05
  lstm_l100_s0.1:
    data: train.parquet
    arch: lstm
    epochs_run: 11
    stopped: max_minutes
    val_accuracy: 0.9387973948443071
    wall_time_s: 126.4
    length: 100
    noise: 0.1
  lstm_l100_s0.2:
    data: train.parquet
    arch: lstm
    epochs_run: 9
    stopped: max_minutes
    val_accuracy: 0.9294040996489105
    wall_time_s: 127.3
    length: 100
    noise: 0.2
  lstm_l10_s0:
    data: train.parquet
    arch: lstm
    epochs_run: 30
    stopped: epochs
    val_accuracy: 0.9312334994693751
    wall_time_s: 104.0
    length: 10
    noise: 0.0
  lstm_l50_s0:
    data: train.parquet
    arch: lstm
    epochs_run: 21
    stopped: max_minutes
    val_accuracy: 0.9459422833416594
    wall_time_s: 124.1
    length: 50
    noise: 0.0
  lstm_l200_s0:
    data: train.parquet
    arch: lstm
    epochs_run: 6
    stopped: max_minutes
    val_accuracy: 0.9410639368431394
    wall_time_s: 137.7
    length: 200
    noise: 0.0
  lstm_gaussian:
    data: gaussian_train.parquet
    arch: lstm
    epochs_run: 5
    stopped: max_minutes
    val_accuracy: 0.9488321143235567
    wall_time_s: 150.4
    length: 200
    noise: 0.0
  lstm_poisson:
    data: poisson_train.parquet
    arch: lstm
    epochs_run: 5
    stopped: max_minutes
    val_accuracy: 0.9658079104169943
    wall_time_s: 134.9
    length: 200
    noise: 0.0
  lstm_gamma:
    data: gamma_train.parquet
    arch: lstm
    epochs_run: 5
    stopped: max_minutes
    val_accuracy: 0.9598997365052342
    wall_time_s: 144.4
    length: 200
    noise: 0.0
irc:
  k: 100
  lr: 0.1
  restarts: 1
  model_noise: 0.05
  mode: expected
  segment: 10
vi:
  k: 100
  samples: 4
  model_noise: 0.05
