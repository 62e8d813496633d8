# Full scale, after Nav-AdaCoT-2.9M: 718 scenes, about 2.9M steps, about 16 % of them with a chain of thought.
# Task shares follow the paper's sources: ObjectNav (HM3D + MP3D), OVON, Instance ImageNav and EVT-Bench
# tracking (855K of the steps); the paper gives the exact split only as a figure, so the shares are estimates.
# Episodes per scene: 2.9M steps / 718 scenes at about 30 steps per expert episode.
name: nav-adacot-2.9m
seed: 29000000
scenes:
  count: 718
  seed: 718
  min_rooms: 3
  max_rooms: 8
  room_min_size: 2.6
  room_max_size: 5.5
episodes_per_scene: 135
tasks:
  objectnav: {share: 0.38}
  ovon: {share: 0.12}
  imagenav: {share: 0.20}
  track: {share: 0.30}
camera: {preset: habitat, width: 224, height: 224}
trajectory: {step_spacing: 0.25, turn_step_deg: 30.0, horizon: 8}
think:
  target_ratio: 0.16
  fill_to_target: true
  triggers: [episode_start, stop, goal_first_visible, branch, new_room, revisit, doorway, target_occluded,
             distractor_close]
annotator: {name: privileged}
filters:
  - format
  - {name: think_length, options: {min_chars: 60, max_chars: 1500}}
  - {name: summary_length, options: {min_chars: 20, max_chars: 400}}
  - grounding
  - goal_consistency
  - expert_agreement
memory: {max_entries: 6}
splits: {train: 0.96, val: 0.02, test: 0.02}
shards: {max_rows: 20000, row_group_rows: 256, jpeg_quality: 90}
work: {episodes_per_unit: 16, annotation_batch: 16}
