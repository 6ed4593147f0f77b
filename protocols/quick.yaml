# The same family as protocols/paper.yaml, small enough for a full run in minutes on 2 cores.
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
  transitions: 1000
  test_trajectories: 4
  horizon: 20
  target_horizon: 15
  frame_size: 64
