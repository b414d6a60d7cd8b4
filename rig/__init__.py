"""The real hardware: the Dynamixel driver of the OpenManipulator-X (dynamixel.py) and its control
table, a bus emulator speaking the same protocol for tests and benchmarks, and the lever
potentiometer link (lever_link.py). Importing the package imports none of them, so the lever sensor's
side runs without the arm's driver."""
