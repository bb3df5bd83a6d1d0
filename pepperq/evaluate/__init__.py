"""pepperq.evaluate."""
