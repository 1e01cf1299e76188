"""`python -m services.camera`: run the camera service (see `--help`).

`python -m services.camera calibrate ...` makes and checks a calibration
file instead (see `python -m services.camera calibrate --help`).
"""

import sys

from common.service import service_main
from services.camera import service

if __name__ == "__main__":
    if sys.argv[1:2] == ["calibrate"]:
        from services.camera import calibrate

        sys.exit(calibrate.main(sys.argv[2:]))
    service_main("camera", service.Settings, service.main, service.__doc__)
