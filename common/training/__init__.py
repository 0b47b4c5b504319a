"""Learning on a vehicle: local training and evaluation (``local``), ADE/FDE (``metrics``), and the
vehicle's side of client-level differential privacy (``privacy``)."""
