# navdata loop from the compact checkpoint at twice the collection and evaluation of loop-compact.yaml, three
# rounds (README "Closing the loop"). Compare modes with --set collect.mode=naive|expert, the RL term with
# --set train.rl_lambda=0.01; everything else stays fixed.
name: loop-compact-r3
start: out/loop-start/001200              # a copy of the trainer experiment's compact checkpoint (step 1200)
data: [out/small]                          # the original shards, mixed into every post-training round
rounds: 3
seed: 0
collect:
  mode: hybrid
  episodes: {objectnav: 12, track: 6}      # per round, on training apartments (scene seeds 100000 + 1000 r + i)
  scene_base: 100000
  takeover: {window: 15, stuck_radius: 0.25, oscillation_path: 1.0, oscillation_net: 0.3, timeout: 100}
evaluate:
  episodes: {objectnav: 16, track: 16}     # the same evaluation episodes every round (scene seeds >= 900000)
  seed: 0
train:
  steps_per_round: 150
  episodes_per_source: 60                  # a seeded subset of each dataset's train episodes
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
