# KITTI BEV route (`pgat-slam train --kitti-bev DIR --kitti-sim ...`): the README's "bev-fourier and the
# aligned context" rows. Positives up to the evaluation's 25 m radius (the simulated recipe's 10 m leaves out
# the revisits a lane or two away); validation AR@1 every 2 epochs, the correction weight g also tried at
# each grid value; the residual head compares +-5 aligned neighbours (learned weights, start at the base).
# The KITTI route also fits the head's base weight and bias to the training pairs (train.calibrate_head).
model:
  context: 5
train:
  pairs_per_epoch: 1024
  select_every: 2
  correction_grid: [0.5, 1, 2, 4]
  pos_radius: 25
  neg_radius: 25
