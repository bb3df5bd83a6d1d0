"""pepperq.track."""
