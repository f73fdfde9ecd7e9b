"""Taichi particle simulation of the paper's three scenes (standing in for NVIDIA FleX)."""
