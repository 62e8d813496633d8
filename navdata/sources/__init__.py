"""Episode and sample sources beyond the simulator: open-world video QA (`videoqa`) and robot logs (`rosbag`)."""
