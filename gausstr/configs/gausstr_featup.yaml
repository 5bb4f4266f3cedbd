# GaussTR-FeatUp: MaskCLIP + FeatUp features (512-d, precomputed, patch 16) on 432 x 768 images,
# with the auxiliary Grounded-SAM 2 segmentation head (11.70 mIoU on Occ3D-nuScenes val).
name: gausstr_featup
seed: 0
model:
  feature_source: precomputed
  feature_dim: 512
  patch_size: 16
  embed_dim: 256
  num_layers: 3
  num_queries: 300
  num_heads: 8
  num_levels: 4
  num_points: 4
  ffn_dim: 2048
  dropout: 0.1
  quirks:
    global_self_attention: false  # the authors' per-view self-attention
  depth_max: 51.2
  pca_dim: 128
  feat_loss_weight: 5.0
  seg_classes: 26
  render:
    backend: auto
    near: 0.1
    far: 100.0
vocab:
  prototypes: checkpoints/text_proto_embeds_clip.pth
  density_threshold: 0.04
  filter_gaussians: false
data:
  index: data/nuscenes_index
  dataroot: data/nuscenes
  occ_root: data/nuscenes/gts
  depth_dir: data/nuscenes_metric3d
  feature_dir: data/nuscenes_featup
  seg_dir: data/nuscenes_grounded_sam2
  image_size: [432, 768]
  resize: 0.48
  batch_size: 1
  num_workers: 4
train:
  epochs: 24
  lr: 2.0e-4
  weight_decay: 5.0e-3
  warmup_iters: 200
  warmup_ratio: 1.0e-3
  lr_steps: [16]
  grad_clip: 35.0
  amp: true
eval:
  mask: camera
