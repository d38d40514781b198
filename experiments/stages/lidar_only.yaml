# Reference: LiDAR_full expert + head, clean inputs.
network: lidar_only
