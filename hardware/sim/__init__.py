"""The simulated rig: emulated CiA 402 drives, twin physics and a rendered camera."""
