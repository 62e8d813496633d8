# An example `navdata mix` spec: navigation steps from a build mixed with the three open-world video QA sources
# the seed paper co-trains on. Paths are relative to the directory you run `navdata mix` from; download the QA sets
# yourself (annotation JSON files plus the videos / ScanNet frames they reference).
#   navdata build manifests/mini.yaml --out out/mini
#   navdata mix manifests/mix-example.yaml --out out/mix
name: nav-adacot-mini-plus-videoqa
seed: 0
split: train                  # the output split
# total: 100000               # optional cap on the mixture's rows
nav_history_frames: 4         # nav rows carry the episode's last 4 frames, current one last
video: {fps: 1.0, max_frames: 32, max_side: 448}   # 1 FPS, as the seed paper samples
shards: {max_rows: 2000, row_group_rows: 64, jpeg_quality: 90}
sources:
  # ratios are relative shares (normalised); the mixture is the largest in which every source keeps its share
  # without exceeding its rows or its cap. Give no ratio anywhere to take every source whole (up to its cap).
  - {name: nav, kind: nav, path: out/mini, split: train, ratio: 0.6}
  - name: llava-video
    kind: videoqa
    format: llava_video_178k
    annotations: [qa/LLaVA-Video-178K/0_30_s_academic_v0_1/0_30_s_academic_oe_v0_1_qa_processed.json]
    media_root: qa/LLaVA-Video-178K/0_30_s_academic_v0_1
    ratio: 0.25
    cap: 50000
  - name: video-r1-cot
    kind: videoqa
    format: video_r1
    annotations: [qa/Video-R1/Video-R1-COT-165k.json]
    media_root: qa/Video-R1
    ratio: 0.1
  - name: scanqa
    kind: videoqa
    format: scanqa
    annotations: [qa/ScanQA/ScanQA_v1.0_train.json]
    media_root: qa/scannet/frames   # <scene_id>/ (or <scene_id>/color/) frame folders, or <scene_id>.mp4
    frame_rate: 30.0                # of the frame folders: ScanNet's RGB stream; lower it for subsampled exports
    ratio: 0.05
