"""Training data: dataset statistics, training samples and their collate, augmentation, the latent cache.

Datasets themselves (the ``Episode`` interface, LeRobot v3 / HDF5 readers and writers) are :mod:`sawam.formats`."""
