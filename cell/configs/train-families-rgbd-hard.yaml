# The family RGB-D checkpoint, trained on (`cell train --init cell/checkpoints/families-rgbd.pt`) with the
# bootstrapped segmentation loss: only the hardest fifth of the known pixels of each batch (per process under
# torchrun) are averaged, object and background pixels counting alike (no seg_object_weight). At the
# plain loss the model reported about 1.5 classes per image that were not there (clutter and patterned
# tables called thin objects), with presences that overlapped those of the thin objects it did find; those
# pixels are few, and among the easy table pixels they carried almost no weight.
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
  input: rgbd
epochs: 10
lr: 2.0e-4
lr_decay_per_epoch: 0.15
batch_size: 8
seed: 4
input_size: 240
augment: true
sensor_effects: true
val_max_images: 300
split_negatives: true
seg_hard_fraction: 0.2
