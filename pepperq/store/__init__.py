"""pepperq.store."""
