"""`python -m services.clip`: run the clip service (see `--help`)."""

from common.service import service_main
from services.clip import service

if __name__ == "__main__":
    # Ready once the model is loaded and the scoring loop runs (common.scorer.run_scorer says so).
    service_main("clip", service.Settings, service.main, service.__doc__, ready_at_start=False)
