"""Trajectory models: the registry (``registry.build_model``) with the LSTM encoder–decoder, and the
Social-LSTM family with the constant-velocity baseline (``social_lstm``)."""
