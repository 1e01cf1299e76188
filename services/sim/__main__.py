"""`python -m services.sim`: run the simulator (see `--help`)."""

from common.service import service_main
from services.sim import service

if __name__ == "__main__":
    service_main("sim", service.Settings, service.main, service.__doc__)
