"""anatomap pipeline: LiTS/MSD NIfTI volumes and segmentations in, scenarios out."""
