"""Training: the loop (trainer), the objective of a step (the LiDARTouch losses over scales and
sources), distributed data parallel, the run's logs."""
