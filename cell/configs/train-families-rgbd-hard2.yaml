# The family RGB-D checkpoint's fourth phase: the bootstrapped phase (`train-families-rgbd-hard.yaml`) continued
# from its best checkpoint (`cell train --init cell/checkpoints/families-rgbd.pt`, the third phase's epoch 5)
# at half its learning rate, with another seed for the crops and augmentation. Its epoch 6, the best on its
# validation subset (88.1 % image-wise; the subset is drawn with the seed), is what the fifth phase
# (`train-families-rgbd-hard3.yaml`) continues.
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
  input: rgbd
epochs: 8
lr: 1.0e-4
lr_decay_per_epoch: 0.15
batch_size: 8
seed: 5
input_size: 240
augment: true
sensor_effects: true
val_max_images: 300
split_negatives: true
seg_hard_fraction: 0.2
