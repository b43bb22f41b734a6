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
epochs: 40
batches_per_epoch: 200
patience: 6
val_fraction: 0.1
val_windows: 1024
seed: 0
threads: 1
relabel: 0.8       # share of each batch relabelled with counterfactual characters
