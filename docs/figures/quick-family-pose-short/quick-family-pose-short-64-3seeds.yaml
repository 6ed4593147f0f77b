# protocols/quick-family-pose-short-3seeds.yaml with 64 looks of 125 transitions instead of 16 of 500
# (the same 8000 family-pass images): docs/results.md section 12, "The main job, shortened".
name: quick-family-pose-short-64-3seeds
seed: 0
# Three seeds of the whole run: report.json gives every headline number per seed and as mean ± std.
seeds: [0, 1, 2]
scenario: my_way_home
sequence:
  - name: source
    family: {looks: 64, seed: 0, light: [120, 255], transitions: 125}
  - name: target1
    appearance:
      textures: {BIGBRIK1: STONE2, BIGDOOR2: WOOD1, CEIL4_2: REDWALL1, CRATE2: PGREEN,
                 COMP01: COMPBLUE, TLITE6_1: DOGRMSC, FLOOR1_6: MARBLE1, SILVER2: PANEL1,
                 SFALL2: ROCKRED1}
  - name: target2
    appearance:
      textures: {BIGBRIK1: DOKGRIR, BIGDOOR2: BROWN1, CEIL4_2: ZZWOLF9, CRATE2: CEMENT1,
                 COMP01: SKSNAKE4, TLITE6_1: MODWALL4, FLOOR1_6: GSTONE1, SILVER2: TANROCK2,
                 SFALL2: METAL1, FLAT1_1: FLOOR1_7}
  - name: target3
    appearance:
      textures: {BIGBRIK1: STONE2, BIGDOOR2: WOOD1, CEIL4_2: REDWALL1, CRATE2: PGREEN,
                 COMP01: COMPBLUE, TLITE6_1: DOGRMSC, FLOOR1_6: MARBLE1, SILVER2: PANEL1,
                 SFALL2: ROCKRED1}
      light: 128
data:
  transitions: 1000
  test_trajectories: 4
  horizon: 20
  target_horizon: 15
  frame_size: 64
  source_transitions: 5000
# Small widths and few epochs: TEM and the Oh baseline train on the source's 5000 transitions,
# the Oh chain on each target's 1000.
model:
  latent_dim: 32
  head_channels: 16
  core_channels: [32, 64, 128]
  predictor_hidden: 256
  predictor_factors: 256
  look_dim: 32
  dynamics: pose
  pose_map: 5000
  pose_hypotheses: 8
training:
  # the source pass (2 epochs of 5000 frames), then 1 pass over the family's 16 x 500
  # (look, pose) pairs
  phase1: {epochs: 2, batch_size: 32, lr: 0.002, kl_weight: 0.1, family_epochs: 1}
  phase2: {epochs: 12, batch_size: 32, lr: 0.002, beta: 0.1, unroll: 3}
baseline:
  channels: [16, 32, 32, 32]
  kernels: [8, 6, 6, 4]
  hidden: 256
  factors: 256
  curriculum:
    - {steps: 1, epochs: 4, lr: 0.001, batch_size: 32, schedule: onecycle}
    - {steps: 3, epochs: 1, lr: 0.0003, batch_size: 16}
  # the fine-tuned chain's model right after each target: one Oh training fewer per target, so
  # the main job stays within 5 minutes on 2 cores (benchmarks/family.py trains it from scratch)
  oh_full: finetuned
adapt:
  method: zero-shot
  target_observations: 1
evaluation:
  unseen_looks: 4
  context: 8
