# KITTI BEV route with the multi-view encoder (`pgat-slam train --kitti-bev DIR ...`, whose default encoder
# is bev-fourier-views): kitti_context.yaml's recipe (positives up to 25 m, +-5 aligned neighbours, AR@1
# selection every 2 epochs on the held-out validation copies, the correction weight g tried on a grid), and the
# views weight u (0: the views' mean cosine, the base; 1: their max) tried on a grid as well, since four
# short epochs move it little from 0, and the aligned context's weights set to a share t of the uniform mean
# over the +-5 aligned pairs (t = 1: SeqSLAM's sequence score), alone and with each u.
model:
  context: 5
train:
  epochs: 4  # as in the README's KITTI runs ("Lateral views")
  pairs_per_epoch: 1024
  select_every: 2
  correction_grid: [0.5, 1, 2, 4]
  view_grid: [0.25, 0.5, 1]
  context_grid: [0.5, 1]
  pos_radius: 25
  neg_radius: 25
