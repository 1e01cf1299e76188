"""`python -m services.camera`: run the camera service (see `--help`)."""

from common.service import service_main
from services.camera import service

if __name__ == "__main__":
    service_main("camera", service.Settings, service.main, service.__doc__)
