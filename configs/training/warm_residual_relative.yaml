# The shipped checkpoint pgat_sim_small_residual.pt: the body of pgat_sim_small.pt (principal-axis frame, cosine
# head) warm-started into the rotation-free relative frame with the residual score head. The positional MLP sees
# other features than it was trained on and re-learns them in the 5 epochs (init_other_frame).
# Validation holds out the last runs, i.e. world 11 when trained with `--worlds 1,2,3,4,5,6,11`; the correction
# weight g and the epoch are chosen there, never on the held-out worlds 7 and 8.
model: {score_head: residual, frame: relative}
train:
  init_from: pgat_slam/checkpoints/pgat_sim_small.pt
  init_other_frame: true
  val_split: run
  val_fraction: 0.143
  select_every: 1
  correction_grid: [1, 2, 4, 8, 16, 32, 1000]
