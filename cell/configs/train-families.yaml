# Training configuration of the family checkpoint: the shipped light model's architecture, started from
# its weights (`cell train --init cell/checkpoints/light.pt`) and trained on object families in randomised
# scenes (`cell dataset synth --objects sampled --randomise`; the README has the exact commands).
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
  input: rgb
epochs: 10
lr: 5.0e-4
lr_decay_per_epoch: 0.3
batch_size: 8
seed: 3
input_size: 240
augment: true
sensor_effects: true
val_max_images: 300
split_negatives: true
seg_object_weight: 5.0
