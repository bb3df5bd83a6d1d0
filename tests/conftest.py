import os
import tempfile

# Keep Prefect and anything else from writing into the developer's home during tests.
os.environ.setdefault("PREFECT_HOME", tempfile.mkdtemp(prefix="pepperq-prefect-"))
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
# The ephemeral server a flow subprocess starts gets 20 s by default: too little on a loaded 2-core machine.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")

# Inference and training call torch.set_flush_denormal(True) (denormals made a MobileNet 50x slower here), which
# sets process-wide CPU state: Hypothesis float strategies in this process must not ask for subnormal floats.
