"""The physics: plant models, sensor models, and the plant side of a run."""
