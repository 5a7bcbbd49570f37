# The reference controller firmware: one portable core (src/), thin boards (board/).
#   make            both targets
#   make host       build/host/trussalign-fw-host: the core as a process on a pty, with ASan/UBSan
#   make avr        build/avr/trussalign-fw.elf and .hex: ATmega2560 (Arduino Mega 2560 + RAMPS 1.4)
#   make size       flash and static RAM of the AVR build (avr-size)
#   make flash PORT=/dev/ttyACM0   write the AVR build with avrdude (the Mega's bootloader)
# make ARM=K PROJECTORS= builds a board for arm K with no projectors.
ARM ?= L
PROJECTORS ?= L1,L2,K1,K2
DEFS = -DARM_LABEL='"$(ARM)"' -DPROJECTORS='"$(PROJECTORS)"'
CORE = src/core.c src/motion.c src/proto.c
HEADERS = $(wildcard src/*.h board/*.h)
B ?= build

all: host avr

host: $(B)/host/trussalign-fw-host
$(B)/host/trussalign-fw-host: $(CORE) board/host.c $(HEADERS)
	@mkdir -p $(dir $@)
	gcc -std=c11 -O1 -g -Wall -Wextra -Werror -fsanitize=address,undefined -fno-sanitize-recover=undefined \
	    $(DEFS) -o $@ $(CORE) board/host.c

avr: $(B)/avr/trussalign-fw.hex
$(B)/avr/trussalign-fw.elf: $(CORE) board/avr.c $(HEADERS)
	@mkdir -p $(dir $@)
	avr-gcc -std=gnu11 -mmcu=atmega2560 -DF_CPU=16000000UL -Os -Wall -Wextra -Werror \
	    -ffunction-sections -fdata-sections -Wl,--gc-sections $(DEFS) -o $@ $(CORE) board/avr.c
$(B)/avr/trussalign-fw.hex: $(B)/avr/trussalign-fw.elf
	avr-objcopy -O ihex -R .eeprom $< $@

size: $(B)/avr/trussalign-fw.elf
	avr-size --format=avr --mcu=atmega2560 $<

flash: $(B)/avr/trussalign-fw.hex
	avrdude -p atmega2560 -c wiring -P $(PORT) -b 115200 -D -U flash:w:$<:i

clean:
	rm -rf $(B)

.PHONY: all host avr size flash clean
