"""The multirotor model: parameters and presets, state and rotations, the rotors' forces and
torques, and the Newton-Euler equations of motion of one vehicle."""
