"""pepperq.capture."""
