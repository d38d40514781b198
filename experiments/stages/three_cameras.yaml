# Reference: three camera experts + head, clean inputs.
network: three_cameras
