"""Symbolic model specs shipped with rti_qih; each module defines ``spec() -> ModelSpec``."""

SPECS = ("robot_arm_cart", "cart_pendulum", "chen_allgower")
