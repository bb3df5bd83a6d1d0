"""pepperq.report."""
