# The family RGB-D checkpoint's seventh phase: the shipped fifth-phase checkpoint (`cell train --init
# cell/checkpoints/families-rgbd.pt`, epoch 2 of `train-families-rgbd-hard3.yaml`) at the fifth's learning
# rate with another seed, on the four training folders and three more rendered from new seeds
# (fam-train-single3, fam-train-multi3, fam-train-multi4; see the README). This run's epoch 1, the best on
# its validation subset (86.0 % image-wise; drawn with the seed from all seven folders, so not comparable
# with the earlier phases' figures), was shipped until a fix of the network's input padding put the fifth
# phase ahead again (see the README). A sixth phase, the fifth continued on the
# four folders at half its rate (2.5e-5, seed 7, 4 epochs), lowered the recall at the threshold on
# fam-val-mixed2 (59.8 % at best against 64.9 % before the padding fix; 63.0 against 68.8 % after it) and
# was not shipped.
model:
  backbone: resnet18
  width: 0.5
  variant: both_c3
  input: rgbd
epochs: 3
lr: 5.0e-5
lr_decay_per_epoch: 0.15
batch_size: 8
seed: 8
input_size: 240
augment: true
sensor_effects: true
val_max_images: 300
split_negatives: true
seg_hard_fraction: 0.2
