"""Your own LiDAR scans, no poses needed.

    python -m streammos_jax.pipeline SCANS --checkpoint ckpt/ --out OUT


formats (.bin / .pcd / .ply readers and writers), source (a folder of scans as the dataset's
sequence), odometry (KISS-ICP poses, KITTI pose files, ATE), sensor_fit (does the data match the
config's sensor), recording (Rerun .rrd), runner (the pipeline), __main__ (the command line).
"""
