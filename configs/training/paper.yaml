# The paper's model and training settings (Section IV-C), at a reduced CPU budget: 9 layers, 4 heads, E = 256,
# the paper's score head and position features, positive rate 0.3, Adam lr 1e-4, batch 256, 200 m subgraphs,
# plain BCE; labels as its reference code (positive < 10 m, negative >= 50 m); the last epoch, no selection.
model:
  preset: paper
  score_head: cosine
  yaw_invariant: false
train:
  positive_rate: 0.3
  lr: 1.0e-4
  batch_size: 256
  max_travel: 200.0
  balanced_loss: false
  neg_radius: 50.0
  selection: last
  yaw_augmentation: false
