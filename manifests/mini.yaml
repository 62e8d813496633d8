# The demo and CI recipe: a few thousand steps over all four tasks, built in a few minutes on 2 cores.
name: nav-adacot-mini
seed: 20250101
scenes:
  count: 10
  seed: 7
  min_rooms: 3
  max_rooms: 5
episodes_per_scene: 12
tasks:
  objectnav: {share: 0.35}
  ovon: {share: 0.15}
  imagenav: {share: 0.20}
  track: {share: 0.30}
camera: {preset: habitat, width: 128, height: 128}
# half the goal episodes explore (search rooms by object-room priors until the goal is in view), half drive the
# shortest path: the demo shows both, and the revisit / ruled-out-room facts only exist in exploring episodes
expert: {shortest: 0.5, explore: 0.5}
trajectory: {step_spacing: 0.25, turn_step_deg: 30.0, horizon: 8}
think:
  target_ratio: 0.16
  fill_to_target: true
  triggers: [episode_start, stop, goal_first_visible, search_choice, branch, new_room, revisit, doorway,
             target_occluded, distractor_close]
annotator: {name: privileged_v2}
filters:
  - format
  - {name: think_length, options: {min_chars: 60, max_chars: 1500}}
  - {name: summary_length, options: {min_chars: 20, max_chars: 400}}
  - grounding
  - goal_consistency
  - expert_agreement
  - consistency
memory: {max_entries: 6}
splits: {train: 0.8, val: 0.1, test: 0.1}
shards: {max_rows: 1000, row_group_rows: 128, jpeg_quality: 90}
work: {episodes_per_unit: 6, annotation_batch: 6}
