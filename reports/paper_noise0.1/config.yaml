command: charsim eval paper --held-out runs/models/data/held.parquet --lstm runs/models/iin_lstm_noise0.1
  --ff runs/models/iin_ff_noise0.1 --noise 0.1 --table1-only --seed 0 --threads 1
  --out runs/paper_noise_T8
paper:
  quick: false
  n: 1000
  lengths:
  - 10
  - 100
  - 200
  noise: 0.1
  figures: false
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
  train_minutes: 10.0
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
train: (not needed)
held_out: runs/models/data/held.parquet
lstm: runs/models/iin_lstm_noise0.1
ff: runs/models/iin_ff_noise0.1
policy: (shipped)
data: {}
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
trained: {}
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
