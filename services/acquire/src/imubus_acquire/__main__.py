"""Entry point of imubus-acquire and `python -m imubus_acquire`."""

from .service import main

if __name__ == "__main__":
    raise SystemExit(main())
