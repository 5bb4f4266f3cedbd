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
  # -> 34.58 / 16.33 (16)
  test_draws: 16
  # beyond the paper, inference only: the paper's depth loss on the *accumulated* rendered
  # depth makes the heads learn to put the Gaussians behind surfaces (dd +13.5 % on average),
  # which loses small objects; half that refinement and 0.65x the scales. Chosen on the train
  # split with the 16-draw model above (IoU / mIoU15): 35.56 / 17.44 (1, 1) -> 44.82 / 20.50
  # (scale 0.75) -> 40.48 / 23.40 (scale 0.75, refine 0.5); refine 0.25: 36.37 / 22.82, 0:
  # 32.32 / 21.26; scale 0.85 with refine 0.5: 35.89 / 21.20. Then on the retrained model of
  # this preset (refine 0.5): scale 0.75 / 0.65 / 0.55: 41.12 / 23.42, 45.15 / 24.74,
  # 43.68 / 23.86
  test_depth_refine: 0.5
  test_scale: 0.65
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
  epochs: 4
  lr: 1.0e-3
  warmup_iters: 20
  lr_steps: [3]
  amp: false
  log_interval: 5
  checkpoint_interval: 100
  # beyond the paper (README "Beyond the paper"): off here. On top of model.feature_lift (160
  # steps from scratch, train split) the 3D loss (lifted_loss_weight 2.0) lowered IoU / mIoU15
  # 25.43 / 11.71 -> 21.05 / 10.87; temporal rendering (temporal_weight 0.5, data.adjacent
  # [-1, 1] + data.adjacent_maps) gave 25.62 / 12.02, within noise, at ~1.5x the step time.
  lifted_loss_weight: 0.0
  temporal_weight: 0.0
eval:
  mask: camera
