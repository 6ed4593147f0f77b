# protocols/paper.yaml with the pose core (model.dynamics: pose) as docs/results.md section 9
# measured it at paper scale: 50,000 source transitions, a map of all of them, phase I 2 epochs,
# phase II 16, 16 context frames (0.57 +- 0.02 of the mean image over 50 steps, 20.8 dB at
# k = 10, 3 seeds). The targets keep 5000 transitions. The Oh baseline gets its published input
# (4 stacked frames) and the same 50,000 source transitions, with one epoch per curriculum stage:
# as many 1-step updates as paper.yaml's 10 epochs of 5000 and more multi-step ones.
name: paper-pose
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
  transitions: 5000
  source_transitions: 50000
  test_trajectories: 10
  horizon: 50
  target_horizon: 30
  frame_size: 64
# The widths are paper.yaml's (z = 64; the Oh baseline at its published widths). Phase I is 2
# epochs of the 50,000 (100,000 images, against paper.yaml's 22 x 5000), phase II 16. The
# fine-tuning stages and oh_full are paper.yaml's: the fine-tuned model right after its target.
model:
  latent_dim: 64
  head_channels: 32
  core_channels: [64, 128, 256]
  predictor_hidden: 1024
  predictor_factors: 1024
  dynamics: pose
  pose_map: 50000
training:
  phase1: {epochs: 2, batch_size: 32, lr: 0.001, kl_weight: 0.1}
  phase2: {epochs: 16, batch_size: 64, lr: 0.001, beta: 0.1, unroll: 5}
baseline:
  history: 4
  channels: [64, 128, 128, 128]
  kernels: [8, 6, 6, 4]
  hidden: 2048
  factors: 2048
  curriculum:
    - {steps: 1, epochs: 1, lr: 0.0003, batch_size: 32, schedule: onecycle}
    - {steps: 3, epochs: 1, lr: 0.0001, batch_size: 16}
    - {steps: 5, epochs: 1, lr: 0.00005, batch_size: 16}
  finetune:
    - {steps: 1, epochs: 4, lr: 0.0003, batch_size: 32, schedule: onecycle}
    - {steps: 3, epochs: 1, lr: 0.0001, batch_size: 16}
    - {steps: 5, epochs: 1, lr: 0.00005, batch_size: 16}
  oh_full: finetuned
# The paper's recipe (Algorithm 1), from one target observation and no transitions. `method:
# auto` (the default) would pick the best measured zero-interaction method instead.
adapt:
  method: paper
evaluation:
  context: 16
