# Standalone RTI controller (exported by codegen/c_export.py).  Needs only a C99 compiler:
#   make            librti.a (static), librti.so (for ctypes), rti_bench (timing main)
#   make CC=arm-none-eabi-gcc librti.a     cross-compile the library alone
# WARN applies to the controller's own sources, OSQP_WARN to OSQP's generated solver.
#   make OPT="-O3 -march=native"   a build for this machine only (about 1.8x faster ADMM iterations on x86-64)
# FPFLAGS keeps floating point unfused whatever CFLAGS say: the controller then computes bit for bit
# what the Python controller computes.
ifeq ($(origin CC),default)
CC = gcc
endif
OPT ?= -O3
CFLAGS ?= $(OPT) -std=c99 -fPIC
FPFLAGS = -ffp-contract=off
WARN ?= -Wall -Wextra
OSQP_WARN ?=
INCLUDES = -I. -Iosqp -Iosqp/inc/public -Iosqp/inc/private
LDLIBS = -lm
AR ?= ar

OSQP_SRCS := $(wildcard osqp/src/*.c) $(wildcard osqp/*workspace.c)
OSQP_OBJS := $(OSQP_SRCS:.c=.o)
OWN_OBJS := rti.o rti_data.o

.PHONY: all clean
all: librti.a librti.so rti_bench

osqp/%.o: osqp/%.c
	$(CC) $(CFLAGS) $(FPFLAGS) $(OSQP_WARN) $(INCLUDES) -c $< -o $@

rti.o: rti.c rti.h rti_data.h rti_model.h
	$(CC) $(CFLAGS) $(FPFLAGS) $(WARN) $(INCLUDES) -c $< -o $@

rti_data.o: rti_data.c rti_data.h
	$(CC) $(CFLAGS) $(FPFLAGS) $(WARN) $(INCLUDES) -c $< -o $@

librti.a: $(OWN_OBJS) $(OSQP_OBJS)
	$(AR) rcs $@ $^

librti.so: $(OWN_OBJS) $(OSQP_OBJS)
	$(CC) $(CFLAGS) $(FPFLAGS) -shared -o $@ $^ $(LDLIBS)

rti_bench: rti_bench.c librti.a rti.h
	$(CC) $(CFLAGS) $(FPFLAGS) $(WARN) -D_POSIX_C_SOURCE=199309L $(INCLUDES) rti_bench.c librti.a $(LDLIBS) -o $@

clean:
	rm -f $(OWN_OBJS) $(OSQP_OBJS) librti.a librti.so rti_bench
