"""Helpers for the simulator's tests: free ports, starting and stopping `agent-sim`, pymavlink clients."""
