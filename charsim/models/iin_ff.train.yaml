# Training config of the shipped feed-forward IIN; make models runs
#   charsim train iin --data runs/models/data/train.parquet --config charsim/models/iin_ff.train.yaml --out runs/models/iin_ff
arch: ff
hidden: 128
layers: 2
length: 1
noise: 0.0
loss: mse
lr: 0.002
batch: 512
epochs: 30
batches_per_epoch: 200
patience: 6
val_fraction: 0.1
val_windows: 1024
seed: 0
threads: 1
relabel: 0.8
