# Diagnosis (d, e): the trained MMEN with the route forced to each sensor, per failure case; the
# main gate's regret against the best route; in cases 3-5, the LiDAR crop on disabled columns.
network: mmen
objective: diagnose
diagnosis: mmen_routes
needs: [s3]
