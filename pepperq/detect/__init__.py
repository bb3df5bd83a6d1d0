"""pepperq.detect."""
