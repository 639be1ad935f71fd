# The family RGB-D checkpoint's ninth phase: the eighth phase's shipped epoch 2 (`cell train --init
# cell/checkpoints/families-rgbd.pt`) at the same learning rate with another seed, on six multi-object folders
# of new scenes (three of them targeting the stapler, spectacle case, lipstick and toothbrush: see the README).
# Not shipped: after its first epoch, with the shipped verifier, recall at 1 false detection per 100 images fell to
# 79.8 % on fam-val-mixed3 and 68.2 % on fam-val-mixed2 (shipped 83.8 and 81.8 %); it was stopped there.
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
  input: rgbd
epochs: 3
lr: 5.0e-5
lr_decay_per_epoch: 0.15
batch_size: 8
seed: 10
input_size: 240
augment: true
sensor_effects: true
val_max_images: 300
split_negatives: true
seg_hard_fraction: 0.2
