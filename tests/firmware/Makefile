# The simavr harness of the firmware tests (Debian: libsimavr-dev libelf-dev).
B ?= build
$(B)/harness: harness.c ../../hardware/firmware/board/pins.h ../../hardware/firmware/board/drop.h
	@mkdir -p $(B)
	gcc -std=c11 -O2 -Wall -Wextra -o $@ harness.c -lsimavr -lelf -lpthread
clean:
	rm -rf $(B)
.PHONY: clean
