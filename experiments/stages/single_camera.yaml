# Reference: the center camera's expert + head, clean inputs.
network: single_camera
