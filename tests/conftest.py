import os
import tempfile

# Keep Prefect and anything else from writing into the developer's home during tests.
os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="pepperq-prefect-"))
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
