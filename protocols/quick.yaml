# The same family as protocols/paper.yaml, small enough for a full run within 5 minutes on 2
# cores: protocols/quick-pose.yaml (the pose core on 5000 source transitions, 8 context frames, 8
# localisation hypotheses; its source curve is below copy-last and the mean D_T image at every
# step) with the fine-tuned chain's model as each target's oh_full, one Oh training fewer per
# target (docs/results.md section 13). protocols/quick-markov.yaml keeps the paper's core.
name: quick
seed: 0
scenario: my_way_home
sequence:
  - name: source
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
  source_transitions: 5000
  test_trajectories: 8
  horizon: 20
  target_horizon: 15
  frame_size: 64
# Small widths and few epochs: TEM (phase I + II) and the Oh baseline train on the source's
# 5000 transitions and each target's 1000 in minutes on 2 cores.
model:
  latent_dim: 32
  head_channels: 16
  core_channels: [32, 64, 128]
  predictor_hidden: 256
  predictor_factors: 256
  dynamics: pose
  pose_map: 5000
  pose_hypotheses: 8
training:
  phase1: {epochs: 3, batch_size: 32, lr: 0.002, kl_weight: 0.1}
  phase2: {epochs: 20, batch_size: 32, lr: 0.002, beta: 0.1, unroll: 3}
baseline:
  channels: [16, 32, 32, 32]
  kernels: [8, 6, 6, 4]
  hidden: 256
  factors: 256
  curriculum:
    - {steps: 1, epochs: 4, lr: 0.001, batch_size: 32, schedule: onecycle}
    - {steps: 3, epochs: 1, lr: 0.0003, batch_size: 16}
  # the fine-tuned chain's model right after each target (as the main job)
  oh_full: finetuned
adapt:
  epochs: 1   # one pass over the 5000 source frames: about the steps of 5 over 1000
evaluation:
  context: 8
