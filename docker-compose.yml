# imubus on a companion computer, secured: a zenohd router with TLS, credentials and access
# control by role, and the four services as its clients with the pipeline role.
#   docker compose up --build
# The one-shot secure-init service writes the deployment (CA, router certificate, credentials,
# Zenoh configs: docs/deployment.md) into the "secure" volume the first time and keeps it after.
# Add the names the robot is reached by to its --host list (here the router's service name,
# zenohd, for the services), and hand the monitors monitor.json5 from that volume:
#   docker compose cp secure-init:/secure/monitor.json5 .
#   imubus-viz --zenoh-config monitor.json5 --zenoh-connect tls/ROBOT:7447     (on the laptop)
#
# Kept to a small YAML subset (block mappings, block sequences, JSON-style flow sequences and
# maps, plain or double-quoted scalars, whole-line comments) that tests/test_compose.py reads
# without a YAML library.
#
# Only the router's TLS port is open to the network; the web viewer's ports are published on the
# host loopback only (reach them through an SSH tunnel, or better run viz on the laptop).
#
# The acquire service runs the simulator; for a real board, change its command to the serial
# source and pass the device through (devices: ["/dev/ttyUSB0:/dev/ttyUSB0"]).

services:
  secure-init:
    build:
      context: .
      target: secure
    image: "imubus-secure:0.1.0"
    entrypoint: ["python", "-m", "imubus_contract.secure"]
    command: ["init", "/secure", "--keep", "--host", "zenohd", "--owner", "10001:10001"]
    volumes:
      - "secure:/secure"
    restart: "no"

  zenohd:
    image: "eclipse/zenoh:1.10.2"
    command: ["-c", "/secure/router.json5", "--rest-http-port", "none"]
    ports:
      - "7447:7447"
    volumes:
      - "secure:/secure:ro"
    depends_on: {"secure-init": {"condition": "service_completed_successfully"}}
    restart: unless-stopped
    init: true

  acquire:
    build:
      context: .
      target: acquire
    image: "imubus-acquire:0.1.0"
    entrypoint: ["imubus-acquire"]
    command: ["--source", "sim", "--rate", "200"]
    environment:
      IMUBUS_DEVICE: "imu0"
      IMUBUS_ZENOH_CONFIG: "/secure/pipeline.json5"
      IMUBUS_ZENOH_MODE: "client"
      IMUBUS_ZENOH_CONNECT: "tls/zenohd:7447"
    volumes:
      - "secure:/secure:ro"
    depends_on:
      - zenohd
    restart: unless-stopped
    init: true

  calibrate:
    build:
      context: .
      target: calibrate
    image: "imubus-calibrate:0.1.0"
    entrypoint: ["imubus-calibrate"]
    command: ["--profile", "acc_gyro", "--calibration-dir", "/data/calibrations"]
    environment:
      IMUBUS_DEVICE: "imu0"
      IMUBUS_ZENOH_CONFIG: "/secure/pipeline.json5"
      IMUBUS_ZENOH_MODE: "client"
      IMUBUS_ZENOH_CONNECT: "tls/zenohd:7447"
    volumes:
      - "secure:/secure:ro"
      - "calibrations:/data/calibrations"
    depends_on:
      - zenohd
    restart: unless-stopped
    init: true

  fuse:
    build:
      context: .
      target: fuse
    image: "imubus-fuse:0.1.0"
    entrypoint: ["imubus-fuse"]
    command: ["--algorithm", "inertial"]
    environment:
      IMUBUS_DEVICE: "imu0"
      IMUBUS_ZENOH_CONFIG: "/secure/pipeline.json5"
      IMUBUS_ZENOH_MODE: "client"
      IMUBUS_ZENOH_CONNECT: "tls/zenohd:7447"
    volumes:
      - "secure:/secure:ro"
    depends_on:
      - zenohd
    restart: unless-stopped
    init: true

  viz:
    build:
      context: .
      target: viz
    image: "imubus-viz:0.1.0"
    entrypoint: ["imubus-viz"]
    command: ["--mode", "web", "--bind", "0.0.0.0", "--web-port", "9090", "--grpc-port", "9876", "--rrd", "/data/imubus.rrd"]
    environment:
      IMUBUS_DEVICE: "imu0"
      IMUBUS_ZENOH_CONFIG: "/secure/monitor.json5"
      IMUBUS_ZENOH_MODE: "client"
      IMUBUS_ZENOH_CONNECT: "tls/zenohd:7447"
    ports:
      - "127.0.0.1:9090:9090"
      - "127.0.0.1:9876:9876"
    volumes:
      - "secure:/secure:ro"
      - "recordings:/data"
    depends_on:
      - zenohd
    restart: unless-stopped
    init: true

volumes:
  secure: {}
  recordings: {}
  calibrations: {}
