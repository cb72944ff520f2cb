# Warm start from the shipped checkpoint's body with the residual score head (issue 13's held-out check).
# Validation holds out the last runs, i.e. world 11 when trained with `--worlds 1,2,3,4,5,6,11`; the
# correction weight g and the epoch are chosen there, never on the held-out worlds 7 and 8.
model: {score_head: residual, frame: principal_axis}
train:
  init_from: pgat_slam/checkpoints/pgat_sim_small.pt
  val_split: run
  val_fraction: 0.143
  select_every: 1
  correction_grid: [1, 2, 4, 8, 16, 32, 1000]
