"""Code shared by server and client: codec, config, data, models, training, metrics."""
