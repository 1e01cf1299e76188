"""`python -m services.base`: run the base service (see `--help`)."""

from common.service import service_main
from services.base import service

if __name__ == "__main__":
    service_main("base", service.Settings, service.main, service.__doc__)
