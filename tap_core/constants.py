"""Numbers the whole workbench shares, named once: the policy's control rate and its frames."""

CONTROL_HZ = 5.0  # policies and scripted experts act at 5 Hz (random play runs at 25 Hz)
IMAGE_SIZE = 128  # square policy observations, pixels
