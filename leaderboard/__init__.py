"""Monaco4D leaderboard: a FastAPI server scoring submitted renders against hidden ground truth."""
