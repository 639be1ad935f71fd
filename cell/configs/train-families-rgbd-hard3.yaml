# The family RGB-D checkpoint's fifth phase: the fourth (`train-families-rgbd-hard2.yaml`) continued from its best
# checkpoint (`cell train --init runs/hard2/best.pt`, its epoch 6) at half its learning rate again, with another
# seed. Its epoch 2, the best on its validation subset (85.8 % image-wise; the subset is drawn with the seed, so
# the figure is not comparable with the fourth phase's), was the shipped checkpoint: the seventh phase
# (`train-families-rgbd-hard5.yaml`) replaced it for a while, until a fix of the network's input padding put
# this one ahead again on both threshold-choice sets, and the eighth (`train-families-rgbd-focus.yaml`),
# continued from it, then replaced it (see the README).
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
  input: rgbd
epochs: 3
lr: 5.0e-5
lr_decay_per_epoch: 0.15
batch_size: 8
seed: 6
input_size: 240
augment: true
sensor_effects: true
val_max_images: 300
split_negatives: true
seg_hard_fraction: 0.2
