"""`python -m services.detic`: run the detic service (see `--help`)."""

from common.service import service_main
from services.detic import service

if __name__ == "__main__":
    service_main("detic", service.Settings, service.main, service.__doc__)
