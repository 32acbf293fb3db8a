"""Robot navigation among people: scenes, person models, strategies, the closed loop."""
