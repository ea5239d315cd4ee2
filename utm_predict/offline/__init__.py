"""What the daemon never imports: the TrajAir dataset and its conversion to tlogs, evaluation
(ADE/FDE, calibration, tables), training, and scoring alerts against recorded traffic."""
