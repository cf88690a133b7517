"""Datasets: synthetic trajectory sets for training and testing the operator."""
