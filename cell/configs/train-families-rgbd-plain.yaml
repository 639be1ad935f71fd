# The family RGB-D run continued (`cell train --resume` in the same folder) with the plain segmentation
# loss: after 10 epochs at seg_object_weight 5 the model found 98.7 % of the objects but also reported
# about two classes per image that were not there, so confidently that a presence threshold meeting
# 1 false detection per 100 images kept a third of the true ones. Counting object and background
# pixels alike again for the last epochs brings the scores of those false objects down.
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
  input: rgbd
epochs: 12
lr: 5.0e-4
lr_decay_per_epoch: 0.3
batch_size: 8
seed: 3
input_size: 240
augment: true
sensor_effects: true
val_max_images: 300
split_negatives: true
seg_object_weight: 1.0
