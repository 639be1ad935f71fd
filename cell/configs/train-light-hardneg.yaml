# Third phase of the shipped light model: the second phase's weights fine-tuned with the negatives on
# the target object weighed apart from those off it in the score loss (`split_negatives`), so that a
# cell on the object where no grasp is labelled (a corkscrew's worm) stops scoring like its
# neighbours. Started with `cell train --init runs/light-ft/best.pt` (see the README).
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
epochs: 10
lr: 1.0e-4
lr_decay_per_epoch: 8.0e-5
batch_size: 8
seed: 2
input_size: 240
augment: true
val_max_images: 300
split_negatives: true
