"""Frame sources other than the simulator: recorded sequences, UVC/video devices and GenICam cameras."""
