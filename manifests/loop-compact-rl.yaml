# navdata loop from the compact checkpoint with the RL term (README "Closing the loop"): hybrid collection by a
# sampling learner, post-training (1 - 0.01) SFT + 0.01 PPO-clip on its steps (trainers/rl.py).
# `collect.mode` is the compared variable (hybrid | naive | expert); everything else stays fixed.
name: loop-compact-rl
start: out/loop-start/001200              # a copy of the trainer experiment's compact checkpoint (step 1200)
data: [out/small]                          # the original shards, mixed into every post-training round
rounds: 2
seed: 0
collect:
  mode: hybrid
  episodes: {objectnav: 6, track: 3}       # per round, on training apartments (scene seeds 100000 + 1000 r + i)
  scene_base: 100000
  takeover: {window: 15, stuck_radius: 0.25, oscillation_path: 1.0, oscillation_net: 0.3, timeout: 100}
  rewards: {progress: 1.0, following: 0.1, success: 1.0, collision: 0.1, gamma: 1.0}
evaluate:
  episodes: {objectnav: 8, track: 8}       # the same evaluation episodes every round (scene seeds >= 900000)
  seed: 0
train:
  steps_per_round: 100
  episodes_per_source: 60                  # a seeded subset of each dataset's train episodes
  rl_lambda: 0.01                          # the paper's lambda; the learner samples its trajectories in collection
  rl_clip: 0.2
  rl_max_std: 0.05                         # m (rad for theta): the head's untrained log-std (about 1 m) is capped here
rollout: {width: 128, height: 128, max_steps: 150}
labeling:                                  # the labelling half of a build recipe (as manifests/small.yaml)
  annotator: {name: privileged}
  filters:
    - format
    - {name: think_length, options: {min_chars: 60, max_chars: 1500}}
    - {name: summary_length, options: {min_chars: 20, max_chars: 400}}
    - grounding
    - goal_consistency
    - expert_agreement
  camera: {width: 128, height: 128}
  think: {target_ratio: 0.16}
  memory: {max_entries: 6}
  shards: {max_rows: 2000, row_group_rows: 128, jpeg_quality: 90}
  work: {episodes_per_unit: 4, annotation_batch: 4}
