# imubus on a companion computer: a zenohd router and the four services as its clients.
#   docker compose up --build
# then open http://<host>:9090 for the live web viewer (it streams from gRPC port 9876).
#
# Kept to a small YAML subset (block mappings, block sequences, JSON-style flow sequences,
# plain or double-quoted scalars, whole-line comments) that tests/test_compose.py reads
# without a YAML library.
#
# The router's port is published on the host loopback only: local tools can join the bus
# (imubus ... --zenoh-mode client --zenoh-connect tcp/127.0.0.1:7447), the network cannot.
#
# The acquire service runs the simulator; for a real board, change its command to the serial
# source and pass the device through (devices: ["/dev/ttyUSB0:/dev/ttyUSB0"]).

name: imubus

services:
  zenohd:
    image: "eclipse/zenoh:1.10.2"
    command: ["--listen", "tcp/[::]:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
    ports:
      - "127.0.0.1:7447:7447"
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
      IMUBUS_ZENOH_MODE: "client"
      IMUBUS_ZENOH_CONNECT: "tcp/zenohd:7447"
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
    command: ["--profile", "acc_gyro"]
    environment:
      IMUBUS_DEVICE: "imu0"
      IMUBUS_ZENOH_MODE: "client"
      IMUBUS_ZENOH_CONNECT: "tcp/zenohd:7447"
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
    command: ["--algorithm", "starlino"]
    environment:
      IMUBUS_DEVICE: "imu0"
      IMUBUS_ZENOH_MODE: "client"
      IMUBUS_ZENOH_CONNECT: "tcp/zenohd:7447"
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
    command: ["--mode", "web", "--web-port", "9090", "--grpc-port", "9876", "--rrd", "/data/imubus.rrd"]
    environment:
      IMUBUS_DEVICE: "imu0"
      IMUBUS_ZENOH_MODE: "client"
      IMUBUS_ZENOH_CONNECT: "tcp/zenohd:7447"
    ports:
      - "9090:9090"
      - "9876:9876"
    volumes:
      - "recordings:/data"
    depends_on:
      - zenohd
    restart: unless-stopped
    init: true

volumes:
  recordings: {}
