"""Training: the Lightning module and fit, the day-time pretraining, and the run record."""
