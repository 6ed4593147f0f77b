# The paper's setting (Yan et al. 2019, section IV): one source maze and three targets that move
# the same but look different; 5000 transitions each; K=50 on the source, K=30 on the targets;
# Oh et al.'s paper-scale widths for the baseline. Every key is documented in docs/protocols.md.
name: paper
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
      textures: {BIGBRIK1: PBLUE, BIGDOOR2: BROWN1, CEIL4_2: ZZWOLF9, CRATE2: CEMENT1,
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
