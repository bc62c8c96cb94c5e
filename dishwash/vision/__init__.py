"""The vision module: point clouds from the cameras, segmentation by prompt, object and
environment models, and object poses."""
