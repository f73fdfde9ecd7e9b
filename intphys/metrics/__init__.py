"""Metrics and losses on point sets and images shared by the training stages."""
