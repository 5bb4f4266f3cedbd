# demo: the CPU default behind `gausstr demo`, on the built-in synthetic world (gausstr synth).
# A small GaussTR (same architecture, fewer queries and channels) on precomputed simulated
# language-aligned features. Tuned so the whole demo finishes in minutes on 2 CPU cores.
name: demo
seed: 0
model:
  feature_source: precomputed
  feature_dim: 384
  patch_size: 8
  embed_dim: 64
  neck_channels: 64
  num_layers: 2
  # 200 per view (1,200 Gaussians): train split IoU / mIoU15 25.43 / 11.71 (100) -> 25.52 / 12.76,
  # no measurable step-time cost on the 2-core CPU
  num_queries: 200
  num_heads: 4
  num_levels: 4
  num_points: 4
  ffn_dim: 256
  dropout: 0.0
  pca_dim: 32
  # the synthetic intrinsics are for the small written image (f ~ 139 px), so the paper's 7.5
  # would give Gaussians ~9x nuScenes size; 1.0 keeps them near metric nuScenes size
  scale_factor: 1.0
  render:
    backend: torch
  # beyond the paper (README "Beyond the paper"): each Gaussian's feature is the VFM feature map
  # sampled at its 2D point + a gated residual of feature_head. Chosen on the train split
  # (160 steps from scratch, 100 queries): IoU 19.69 -> 25.43, mIoU15 3.15 -> 11.71.
  feature_lift: true
  # beyond the paper, inference only: the occupancy averaged over 16 draws of random reference
  # points (Gaussians of all draws, opacities / 16). Chosen on the train split with the
  # 200-query feature-lift model: IoU / mIoU15 25.52 / 12.76 (1 draw) -> 33.68 / 15.77 (8)
  # -> 34.58 / 16.33 (16); with the 3D-loss model below (nearest depth): 16 -> 32 draws, seed 0
  # 53.63 / 27.60 -> 54.18 / 28.02, seed 1 44.94 / 25.63 -> 45.47 / 26.15 (48: 45.58 / 26.18);
  # query hits (traffic light / fire hydrant / street sign) 5.9 / 11.8 / 8.3 -> 7.0 / 12.9 / 8.8 %
  test_draws: 32
  # beyond the paper, inference only: the depth refinement's weight and a factor on the scales.
  # Without the 3D loss the paper's accumulated-depth loss puts the Gaussians behind surfaces
  # (dd +13.5 %) and 0.5 / 0.65 were best (train split IoU / mIoU15 45.15 / 24.74); with the
  # 3D loss below the refinement is kept whole (1, the paper) and the scales shrink to 0.5x.
  # Chosen on the train split with the 3D-loss model (test_depth_refine, test_scale): (0.5,
  # 0.65) 42.23 / 22.76, (1, 0.8) 36.88 / 19.61, (1, 0.65) 46.29 / 23.90, (1, 0.57) 51.29 /
  # 25.94, (0.75, 0.57) 49.97 / 25.81, (1, 0.5) 53.95 / 27.11, (1, 0.4) 49.99 / 25.26
  test_depth_refine: 1.0
  test_scale: 0.5
  # beyond the paper, inference only: each Gaussian's depth is its pixel's own (nearest), not
  # the bilinear mix that puts points on a thin object's edge into the free space between it
  # and the background. Chosen on the train split with the 3D-loss model (bilinear -> nearest):
  # seed 0 53.95 / 27.11 -> 53.63 / 27.60 (pedestrian 8.1 -> 9.2, bicycle 19.7 -> 20.7), seed 1
  # 45.06 / 24.86 -> 44.94 / 25.63; nearest with scale 0.45 / 0.55: 53.30 / 27.50, 51.99 / 26.84
  test_depth_sample: nearest
  # beyond the paper, inference only: the open-vocabulary queries voxelise the same Gaussians
  # with 0.85x their trained scales instead of the occupancy's 0.5x: the shrink leaves a thin
  # object's few Gaussians below the density threshold. Chosen on the train split (query hit
  # rates traffic light / fire hydrant / street sign / car at query scale 0.5 -> 0.85 -> 1.0,
  # by the mean of the four): 4 epochs seed 0 7.0 / 12.9 / 8.8 / 96.2 -> 15.2 / 20.2 / 14.8 /
  # 85.8 -> 16.8 / 19.3 / 14.8 / 76.7 %; seed 1 8.8 / 13.5 / 9.2 / 94.4 -> 14.0 / 20.8 / 14.2
  # / 86.6 -> 13.1 / 21.7 / 14.5 / 78.1 %; 6 epochs seed 0 5.7 / 12.2 / 4.9 / 95.7 -> 14.6 /
  # 20.6 / 14.2 / 86.7 -> 17.6 / 19.4 / 17.2 / 82.5 %
  query_scale: 0.85
vocab:
  prototypes: ""
data:
  # `gausstr synth --out data/demo` writes 99 x 176 images (1600 x 900 scaled by 0.11) with
  # 8-pixel feature cells aligned to the bottom: the bottom-aligned 96 x 176 crop is exact.
  index: data/demo
  image_size: [96, 176]
  resize: 1.0
  batch_size: 1
  num_workers: 0
train:
  # 240 steps (40 frames x 6), the learning rate x 0.1 after epoch 5. Chosen on the train split
  # (4 epochs with the drop after 3 -> 6 epochs, 32 test draws): seed 0 54.18 / 28.02 -> 59.46
  # / 29.86, seed 1 45.47 / 26.15 -> 54.04 / 28.11 (5 epochs, seed 0: 56.83 / 28.50)
  epochs: 6
  lr: 1.0e-3
  warmup_iters: 20
  lr_steps: [5]
  amp: false
  log_interval: 5
  checkpoint_interval: 100
  # beyond the paper (README "Beyond the paper"): the 3D loss through the voxelizer, on.
  # On the train split (160 steps from scratch, the model above, 16 test draws) at each model's
  # best test-time setting: without it 45.15 / 24.74 (refine 0.5, scale 0.65), with weight 0.5
  # 53.95 / 27.11 (refine 1, scale 0.5); unproject 35.68 / 28.02. It doubles the step
  # (~1.2 -> ~2.4 s). (Earlier, on single-draw models without the test-time scale, weight 2
  # lowered IoU / mIoU15 25.43 / 11.71 -> 21.05 / 10.87.) Temporal rendering (temporal_weight
  # 0.5, data.adjacent [-1, 1] + data.adjacent_maps) gave 25.62 / 12.02 there, within noise,
  # at ~1.5x the step time: off.
  lifted_loss_weight: 0.5
  temporal_weight: 0.0
eval:
  mask: camera
