"""Simulations that speak a driver's protocol: the leader's firmware, the CAN motors, the Franka.

Each one stands in for a device that cannot be attached here, behind the same interface the real
driver talks to (a pseudo-terminal, python-can's virtual bus, pylibfranka's names), so the driver
code that runs is the code that runs on the hardware.
"""
