#!/bin/sh
# Bring up the SocketCAN interface to the two Faulhaber MCBL 3002 S CF motor controllers.
#
#   sudo deploy/can/can-up.sh [INTERFACE] [BITRATE]      defaults: can0 1000000
#
# The controllers run at 1000 kbit/s (their factory setting; endoscan.toml [can] bitrate must say the same). With
# SocketCAN the bit rate is the interface's, set here: python-can does not set it. restart-ms brings the interface
# back by itself after a bus-off (a cable pulled and plugged in again) instead of leaving it down; the master then
# sees the controllers' boot-up or their node-guarding answers again and reports what it missed.
# Needs iproute2 and the adapter's kernel driver (peak_usb, gs_usb, kvaser_usb, ...: shipped with the kernel).
set -eu

interface="${1:-can0}"
bitrate="${2:-1000000}"

if ! ip link show "$interface" >/dev/null 2>&1; then
    echo "can-up: no network interface $interface: is the CAN adapter plugged in? ('ip -br link' lists them)" >&2
    exit 1
fi
ip link set "$interface" down
ip link set "$interface" type can bitrate "$bitrate" restart-ms 100
# Room for a burst of frames while the console is busy (the default 10 frames drops guard requests under load).
ip link set "$interface" txqueuelen 128
ip link set "$interface" up
ip -details -statistics link show "$interface"
