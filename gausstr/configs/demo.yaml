# demo: the CPU default behind `gausstr demo`, on the built-in synthetic world (gausstr synth).
# A small GaussTR (same architecture, fewer queries and channels) on precomputed simulated
# language-aligned features, with some extensions on (docs/extensions.md). Sized so the whole
# demo finishes in minutes on 2 CPU cores; the figures behind each value: docs/ablations.md.
name: demo
seed: 0  # seeds the weights, the reference points and the data order
model:
  # the synthetic world writes its simulated VFM feature maps to disk (no ViT is run)
  feature_source: precomputed
  feature_dim: 384  # width of those features
  patch_size: 8  # pixels per feature cell
  embed_dim: 64  # query width
  neck_channels: 64  # channels of every pyramid level
  num_layers: 2  # decoder layers, each with its own Gaussian head
  # queries per view (6 views: 1,200 Gaussians per frame)
  num_queries: 200
  num_heads: 4  # heads of the deformable cross-attention (and of the self-attention)
  num_levels: 4  # pyramid levels the cross-attention samples
  num_points: 4  # sampling points per head and level
  ffn_dim: 256  # hidden width of the decoder's FFN
  dropout: 0.0  # no dropout in this short training
  pca_dim: 32  # width the feature loss projects targets and renders to
  # the synthetic intrinsics are those of the small written image, so the paper's 7.5 would
  # make Gaussians far larger than nuScenes'; 1.0 keeps them near metric nuScenes size
  scale_factor: 1.0
  render:
    backend: torch  # the pure-PyTorch renderer (no gsplat on a CPU)
    tile_size: 8  # small renders, few Gaussians per tile: 8 x 8 tiles waste less work than 16 x 16
  extensions:
    # each Gaussian's feature is the VFM feature map sampled at its 2D point plus a gated
    # residual of feature_head (the paper: feature_head alone)
    feature_lift: true
inference:
  # the occupancy averaged over this many draws of random reference points (their Gaussians
  # together, opacities / draws); the paper: 1
  draws: 32
  # the weight of the heads' depth refinement in each mean's depth (1: the paper's, kept whole
  # since the 3D loss below keeps the Gaussians on the surfaces)
  depth_refine: 1.0
  # a factor on every Gaussian's scales before voxelising (the paper: 1); the trained Gaussians
  # are wider than the voxels need once many draws fill the grid
  scale: 0.5
  # each Gaussian's depth is its pixel's own, not the bilinear mix (the paper) that puts points
  # on a thin object's edge into the free space between it and the background
  depth_sample: nearest
  # the open-vocabulary queries voxelise the same Gaussians at this factor instead of `scale`:
  # the occupancy's shrink leaves a thin object's few Gaussians below the density threshold
  query_scale: 0.85
vocab:
  prototypes: ""  # "": the prototypes the synthetic index ships (prototypes.pt)
data:
  index: data/demo  # the index `gausstr synth --out data/demo` writes
  # the bottom-aligned crop of the 99 x 176 synthetic images that is exact on the 8-pixel
  # feature cells (they are aligned to the bottom)
  image_size: [96, 176]
  resize: 1.0  # the synthetic images are written at the network's scale already
  batch_size: 1  # frames per step
  num_workers: 0  # load in the main process
train:
  # 240 steps (40 train frames x 6 epochs)
  epochs: 6
  lr: 1.0e-3  # AdamW learning rate after the warm-up
  warmup_iters: 20  # linear warm-up steps
  lr_steps: [5]  # epochs after which the learning rate is multiplied by 0.1
  amp: false  # CPU: no mixed precision
  log_interval: 5  # steps between log lines
  checkpoint_interval: 100  # steps between resumable checkpoints
  extensions:
    # the 3D loss through the voxelizer: each layer's voxelised Gaussians against the occupancy
    # and features lifted from the frame's own depth estimates (no ground truth); 0: off
    lifted_loss_weight: 0.5
    # temporal rendering into the neighbouring frames (needs data.extensions.adjacent): off
    temporal_weight: 0.0
eval:
  mask: camera  # score the camera-visible voxels (the Occ3D standard)
