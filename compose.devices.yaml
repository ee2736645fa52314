# Real devices instead of the simulators: use on top of compose.yaml.
#
#   docker compose -f compose.yaml -f compose.devices.yaml up
#
# The base station reads its receiver on a serial port passed through to its container
# (NAVTEST_BASE_DEV, default /dev/ttyACM0), or, with NTRIP, replace its command by the
# x-base-ntrip-command below (no device then). Each rover reads its own receiver; in the field
# every rover runs on its robot (`docker compose -f compose.yaml -f compose.devices.yaml up
# rover-1` there, with the router's address in deploy/clients/r1.json5 and the router's
# certificate issued for that address: `navtest certs init deploy/certs --router-name HOST`).
# Corrections received over Zenoh are written back to the receiver on the same port.
# The image's user is in the dialout group, which owns serial devices on Debian/Ubuntu hosts.

# `navtest base` from an NTRIP caster (NTRIP v2, v1 fallback; GGA upstream when asked):
x-base-ntrip-command: &base-ntrip
  [base, --trial, /etc/navtest/trial.toml, --id, base1,
   --ntrip, "${NAVTEST_NTRIP_URL:-http://user:password@caster.example:2101/MOUNT}",
   --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
   --zenoh-config, /deploy/clients/base1.json5]

services:
  base:
    command: [base, --trial, /etc/navtest/trial.toml, --id, base1,
      --serial, /dev/gnss, --baud, "${NAVTEST_BASE_BAUD:-115200}",
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/base1.json5]
    devices:
      - "${NAVTEST_BASE_DEV:-/dev/ttyACM0}:/dev/gnss"
    group_add: [dialout]

  rover-1:
    command: [rover, --trial, /etc/navtest/trial.toml, --id, r1,
      --serial, /dev/gnss, --baud, "${NAVTEST_ROVER_BAUD:-115200}",
      --journal, /data/journals/r1,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/r1.json5]
    devices:
      - "${NAVTEST_R1_DEV:-/dev/ttyUSB0}:/dev/gnss"
    group_add: [dialout]

  rover-2:
    command: [rover, --trial, /etc/navtest/trial.toml, --id, r2,
      --serial, /dev/gnss, --baud, "${NAVTEST_ROVER_BAUD:-115200}",
      --journal, /data/journals/r2,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/r2.json5]
    devices:
      - "${NAVTEST_R2_DEV:-/dev/ttyUSB1}:/dev/gnss"
    group_add: [dialout]

  rover-3:
    # a receiver that serves NMEA/UBX over TCP (e.g. a u-blox on a serial-to-Ethernet bridge)
    command: [rover, --trial, /etc/navtest/trial.toml, --id, r3,
      --tcp, "${NAVTEST_R3_TCP:-192.168.1.50:2947}",
      --journal, /data/journals/r3,
      --mode, client, --connect, "tls/router:7447", --no-default-endpoint,
      --zenoh-config, /deploy/clients/r3.json5]
