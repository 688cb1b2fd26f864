"""The AgileX Piper robot client: a CAN driver, a 30 Hz control loop and a gRPC adapter.

``python -m clients.robot --config robot.yaml`` runs it; see docs/robot.md.
"""
