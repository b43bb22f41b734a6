# Training config of the shipped LSTM IIN; make models runs
#   charsim train iin --data runs/models/data/train.parquet --config charsim/models/iin_lstm.train.yaml --out runs/models/iin_lstm
arch: lstm
hidden: 128
layers: 1
length: 200
noise: 0.0
loss: mse          # deterministic expected-mode characters: paper Remark 3.2
lr: 0.002
batch: 64
epochs: 120
batches_per_epoch: 200
patience: 10
val_fraction: 0.1
val_windows: 1024
seed: 0
threads: 1
relabel: 0.8       # share of each batch relabelled with counterfactual characters
supervise: both    # loss on the end-of-window estimate + on the estimate after every step
readout: last      # the estimate is the latest per-step output, not the average of all
encoder: 1         # one per-step ReLU layer before the LSTM
length_min: 1      # window lengths drawn per batch from [1, 200]: short windows trained too
policy_inputs: 9   # residuals of the frozen universal policy at 9 anchor characters (docs/scenarios.md: IIN training fields; docs/experiments/iin.md)
