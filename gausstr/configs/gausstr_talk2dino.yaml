# GaussTR-Talk2DINO: the paper's best model (12.27 mIoU on Occ3D-nuScenes val).
# Frozen DINOv2 ViT-B/14 with 4 registers run on 504 x 896 images; 768-d Talk2DINO space.
name: gausstr_talk2dino
seed: 0
model:
  feature_source: dinov2
  feature_dim: 768
  patch_size: 14
  vit:
    embed_dim: 768
    depth: 12
    num_heads: 12
    patch_size: 14
    num_registers: 4
    checkpoint: checkpoints/dinov2_vitb14_reg4_pretrain.pth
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
  seg_classes: 0
  render:
    backend: auto
    near: 0.1
    far: 100.0
vocab:
  prototypes: checkpoints/text_proto_embeds_talk2dino.pth
  density_threshold: 0.04
  filter_gaussians: true
  filter_opacity: 0.6
  filter_scale: 0.015
data:
  index: data/nuscenes_index
  dataroot: data/nuscenes
  occ_root: data/nuscenes/gts
  depth_dir: data/nuscenes_metric3d
  feature_dir: ""
  image_size: [504, 896]
  resize: 0.56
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
