"""`python -m services.clip`: run the clip service (see `--help`)."""

from common.service import service_main
from services.clip import service

if __name__ == "__main__":
    service_main("clip", service.Settings, service.main, service.__doc__)
