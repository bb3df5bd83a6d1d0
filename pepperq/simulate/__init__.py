"""pepperq.simulate."""
