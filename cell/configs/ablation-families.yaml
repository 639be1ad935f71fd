# Table I on the object families at a CPU budget:
#   cell ablation --config cell/configs/ablation-families.yaml --init cell/checkpoints/families-rgbd.pt --init-part segmentation ...
# Every row starts its segmentation branch (backbone, fusion, seg head: the same modules in every row)
# from the same trained RGB-D checkpoint and keeps it frozen (weights and batch-norm statistics), so
# that what differs between the rows is what Table I switches: the attention and the feature map the
# grasp head reads. Only the grasp head learns, from scratch. Unlike the paper's generic ImageNet
# backbone, this branch was trained end to end as the both_c3 row (attention at C3) on the same
# families, which may favour that row's features.
model:
  backbone: resnet18
  width: 0.5
  input: rgbd
epochs: 4
lr: 1.0e-3
lr_decay_per_epoch: 0.15
batch_size: 8
seed: 11
input_size: 240
augment: true
sensor_effects: true
val_max_images: 100
split_negatives: true
freeze: segmentation
