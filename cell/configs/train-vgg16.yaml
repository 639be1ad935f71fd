# The paper's configuration: VGG16 backbone, fusion + attention at C3, Adam lr 1e-4 with a per-epoch
# decay of 8e-5, batch 1, 100 epochs, 480x480 crops. Too slow for a CPU (about 2.4 s a step at 480x480
# on two cores); train it on a GPU.
model:
  backbone: vgg16
  variant: both_c3
epochs: 100
lr: 1.0e-4
lr_decay_per_epoch: 8.0e-5
batch_size: 1
seed: 0
input_size: 480
augment: true
val_max_images: 500
