"""Importers: a user's own recordings -> the suite's dataset format (docs/design.md section 8).

``mmx-bench data import-bag`` (ROS1/ROS2 bags, via ``rosbags``) and
``mmx-bench data import-pcap`` (raw VLP-16 captures, via ``velodyne-decoder``), both
with the paper's pre-processing (section IV-B): cameras scaled to 192 x 120 RGB, the
point cloud as the 16 x 450 front-180-degree depth map, 5 Hz synchronisation. The
optional packages are imported only when a command runs, so the rest of the suite
works without them. docs/importing.md is the user's guide.
"""
