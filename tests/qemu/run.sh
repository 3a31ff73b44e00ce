#!/bin/sh
# Boots the emulated-board image interactively: the kernel console (mini
# UART) on this terminal, the MAVLink UART (PL011, /dev/ttyAMA0) on TCP
# port ${MAVLINK_PORT:-5760} (e.g. mavproxy.py --master tcp:127.0.0.1:5760).
# Quit with Ctrl-A X. The SD image is used as it is: changes persist.
set -eu

images=${1:-$(cd "$(dirname "$0")/../.." && pwd)/target/qemu/images}
port=${MAVLINK_PORT:-5760}
exec qemu-system-aarch64 -M raspi3b -m 1G \
    -kernel "$images/Image.gz" -dtb "$images/bcm2837-rpi-3-b.dtb" -initrd "$images/initramfs.gz" \
    -append "$(cat "$(dirname "$0")/cmdline.txt")" \
    -drive "if=sd,file=$images/piflow-rpi3.img,format=raw" \
    -serial "tcp:127.0.0.1:$port,server,nowait" -serial mon:stdio \
    -display none -no-reboot
