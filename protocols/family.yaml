# paper.yaml with the core trained over a family of 16 random looks of the map (issue 12): a
# look-conditioned core (model.look_dim), each target's head made from its first observation
# with no gradient step (adapt.method: zero-shot), oh_full trained from scratch on each target's
# 5000 transitions, and 8 more looks nobody trained on. Every key: docs/protocols.md.
name: family
seed: 0
scenario: my_way_home
sequence:
  - name: source
    family: {looks: 16, seed: 0, light: [120, 255], transitions: 1000}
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
  test_trajectories: 10
  horizon: 50
  target_horizon: 30
  frame_size: 64
# TEM sized as in the prototype recorded in FACTS.md (z = 64, KL weight 0.1, one-cycle LR,
# ~22 epochs; predictor trained on 5-step latent unrolls with beta = 0.1); the Oh et al. baseline
# at its published widths with the 1-, 3-, 5-step curriculum. Epochs and learning rates are
# this project's (the paper gives none; Oh et al. trained for far more updates than fit here).
# Fine-tuning on a target is the same curriculum with fewer epochs (it starts from a trained
# model). Unlike paper.yaml, oh_full is trained from scratch on each target's 5000 transitions
# (issue 12's reference), which costs three more Oh trainings.
model:
  latent_dim: 64
  head_channels: 32
  core_channels: [64, 128, 256]
  predictor_hidden: 1024
  predictor_factors: 1024
  look_dim: 64
training:
  phase1: {epochs: 22, batch_size: 32, lr: 0.001, kl_weight: 0.1, family_epochs: 4}
  phase2: {epochs: 20, batch_size: 64, lr: 0.001, beta: 0.1, unroll: 5}
baseline:
  channels: [64, 128, 128, 128]
  kernels: [8, 6, 6, 4]
  hidden: 2048
  factors: 2048
  curriculum:
    - {steps: 1, epochs: 10, lr: 0.0003, batch_size: 32, schedule: onecycle}
    - {steps: 3, epochs: 2, lr: 0.0001, batch_size: 16}
    - {steps: 5, epochs: 2, lr: 0.00005, batch_size: 16}
  finetune:
    - {steps: 1, epochs: 4, lr: 0.0003, batch_size: 32, schedule: onecycle}
    - {steps: 3, epochs: 1, lr: 0.0001, batch_size: 16}
    - {steps: 5, epochs: 1, lr: 0.00005, batch_size: 16}
  oh_full: scratch
adapt:
  method: zero-shot
evaluation:
  unseen_looks: 8
  # Oh from scratch on each unseen look's own 5000 transitions too (about an hour of one core
  # each), so issue 12's 1.25x test covers the unseen looks and not only the three targets
  unseen_oh_full: true
