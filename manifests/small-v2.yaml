# manifests/small.yaml with the privileged_v2 annotator (four parts, rooms by identity, one memory entry per room) and
# the consistency filter: the same apartments, episodes and frames, other reasoning (README "Ablations").
name: nav-adacot-small-v2
seed: 20251216
scenes:
  count: 64
  seed: 1000
  min_rooms: 3
  max_rooms: 8
episodes_per_scene: 14
tasks:
  objectnav: {share: 0.35}
  ovon: {share: 0.15}
  imagenav: {share: 0.20}
  track: {share: 0.30}
camera: {preset: habitat, width: 128, height: 128}
# 40 % of the goal episodes explore: Habitat-Web (Ramrakhya et al., 2022) found agents cloned from exploring
# demonstrations beat those cloned from shortest paths, and only searching episodes give the memory something to
# hold ("I have already checked the kitchen"); the shortest-path majority keeps enough efficient, SPL-like driving
expert: {shortest: 0.6, explore: 0.4}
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
splits: {train: 0.9, val: 0.05, test: 0.05}
shards: {max_rows: 2000, row_group_rows: 128, jpeg_quality: 90}
work: {episodes_per_unit: 7, annotation_batch: 7}
