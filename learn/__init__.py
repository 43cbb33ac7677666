"""Learning layer of lidartouch (PyTorch): datasets, networks, losses, trainer, evaluation."""
