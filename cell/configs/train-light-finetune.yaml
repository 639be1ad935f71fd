# Second phase of the shipped light model: the same model fine-tuned at a tenth of the learning rate,
# started from the first phase with `cell train --init runs/light/best.pt` (see the README).
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
epochs: 6
lr: 1.0e-4
lr_decay_per_epoch: 8.0e-5
batch_size: 8
seed: 1
input_size: 240
augment: true
val_max_images: 300
