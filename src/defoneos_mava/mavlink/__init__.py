"""MAVLink: a PX4-SITL-style vehicle endpoint backed by the project's own dynamics and
controller (``endpoint``, served by ``python -m defoneos_mava.sitl``), and the pymavlink adapter
that flies a trained policy on PX4 or on that endpoint (``adapter``, ``python -m
defoneos_mava.fly``). ``px4`` holds the protocol facts both sides share (DESIGN §8)."""
