"""The beams an N-beam LiDAR keeps, motion compensation, sparse depth in the image, classical
completion, comparison with a reference, previews."""
