"""The infant on the wearable: the wrist model, its Kalman filter and the sleep (wake-up) models."""
