# An experiment, not the shipped checkpoint: the shipped model's body (pgat_sim_small_residual.pt) warm-started
# with the aligned context (model.context 5) on the simulated recipe; validation holds out world 11 as for the
# shipped model. What it gave, and why the shipped model stays without the context:
# docs/results/kitti_aligned_context.md.
model: {score_head: residual, frame: relative, context: 5}
train:
  init_from: pgat_slam/checkpoints/pgat_sim_small_residual.pt
  val_split: run
  val_fraction: 0.143
  select_every: 1
  correction_grid: [1, 2, 4, 8, 16, 32, 1000]
