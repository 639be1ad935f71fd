# The family RGB-D checkpoint's tenth phase: the eighth phase's shipped epoch 2 (`cell train --init
# cell/checkpoints/families-rgbd.pt`) at the same learning rate with another seed, on three folders of the "all"
# shape set (standing lipsticks, waiter's-friend corkscrews: `cell dataset synth --family-shapes all`) beside three
# base-set folders of new scenes, so that the network learns the added shapes without losing the others.
# Not shipped: after its first epoch, with the shipped verifier continued on its detections (cell verifier
# --verifier-of), 76.4 % on fam-val-all-mixed at 1 false detection per 100 images (shipped 82.3 %); stopped for time.
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
  input: rgbd
epochs: 3
lr: 5.0e-5
lr_decay_per_epoch: 0.15
batch_size: 8
seed: 11
input_size: 240
augment: true
sensor_effects: true
val_max_images: 300
split_negatives: true
seg_hard_fraction: 0.2
