"""`python -m services.fusion`: run the fusion service (see `--help`)."""

from common.service import service_main
from services.fusion import service

if __name__ == "__main__":
    service_main("fusion", service.Settings, service.main, service.__doc__)
