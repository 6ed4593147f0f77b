# tiny_family_pose.yaml with the edge localiser (tests only): 20 steps of its InfoNCE, 8 pairs a step,
# over 5 looks (the family's 3 and 2 more).
name: tiny_family_pose_edges
seed: 0
sequence:
  - name: source
    family: {looks: 3, seed: 0, light: [120, 255], transitions: 32}
  - name: target1
    appearance:
      textures: {BIGBRIK1: STONE2, BIGDOOR2: WOOD1}
      light: 128
data:
  transitions: 64
  source_transitions: 64
  test_trajectories: 2
  horizon: 4
  target_horizon: 3
  frame_size: 32
  explore: {episode_steps: 32}
model: {latent_dim: 8, head_channels: 4, core_channels: [8, 16], predictor_hidden: 16, predictor_factors: 16, look_dim: 6,
        dynamics: pose, pose_map: 48, pose_hypotheses: 2, localiser: edges}
training:
  phase1: {epochs: 1, batch_size: 16, family_epochs: 1, localiser_steps: 20, localiser_batch: 8,
           localiser_looks: 5}
  phase2: {epochs: 1, batch_size: 16}
baseline:
  channels: [8, 8]
  kernels: [4, 4]
  hidden: 32
  factors: 32
  curriculum:
    - {steps: 1, epochs: 1, lr: 0.001, batch_size: 16}
    - {steps: 3, epochs: 1, lr: 0.001, batch_size: 8}
adapt: {method: zero-shot}
evaluation: {strips: 1, strip_steps: 3, unseen_looks: 2, context: 2}
