"""imubus-viz entry point."""

from .service import main

if __name__ == "__main__":
    raise SystemExit(main())
