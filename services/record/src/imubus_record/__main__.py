"""imubus-record entry point."""

from imubus_contract import stopping

stopping.hold()  # before the imports below: a stop while they run is a clean stop

from .service import main

if __name__ == "__main__":
    raise SystemExit(main())
