# The family RGB-D checkpoint's eighth phase, the shipped one: the fifth-phase checkpoint (`cell train --init
# cell/checkpoints/families-rgbd.pt`, as committed before this phase) at the fifth's learning rate with another
# seed, on two folders whose scene targets are the six classes it confused or missed most (stapler,
# screwdriver, spectacle case, lipstick, toothbrush, mouse: `cell dataset synth --targets`, see the README)
# beside two of the original folders, so that those classes are seen about twice as often as the others.
# Run from a copy named focus.yaml, as the checkpoint's command records. Its epoch 2 is shipped: at 1 false
# detection per 100 images it finds 72.2 % of the objects on fam-val-mixed3 and 72.2 % on fam-val-mixed2,
# against 70.6 and 68.8 % for the fifth phase (epochs 1, 3 and 4: 69.8, 67.2 and 68.7 % on fam-val-mixed3).
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
  input: rgbd
epochs: 4
lr: 5.0e-5
lr_decay_per_epoch: 0.15
batch_size: 8
seed: 9
input_size: 240
augment: true
sensor_effects: true
val_max_images: 300
split_negatives: true
seg_hard_fraction: 0.2
