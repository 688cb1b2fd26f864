"""Edge programs (sim and robot clients); they never import torch."""
