# Diagnosis (a) and (b), and section 8's window property: a LiDAR expert + head on each of the
# five fixed 60-degree windows (g_L held at r = -1, -0.5, 0, 0.5, 1), trained side by side on
# clean inputs with lidar_only's recipe; test MSE per window and steering bin, the best window,
# the mean of the five, and the crop toward the true turn side.
network: lidar_windows
