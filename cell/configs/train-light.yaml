# Training configuration of the shipped light model (`cell train --config` this file).
# ResNet-18-like backbone at half width, fusion + target-feature attention at C3 (the paper's best row).
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
epochs: 12
lr: 1.0e-3
lr_decay_per_epoch: 8.0e-5
batch_size: 8
seed: 0
input_size: 240
augment: true
val_max_images: 300
