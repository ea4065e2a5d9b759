# Build the generated kinematics: make; run: ./example
CC ?= cc
CFLAGS ?= -O2 -std=c99

all: libpoecal_robot.a example

libpoecal_robot.a: poecal_robot.o poecal_model.o
	ar rcs $@ $^

%.o: %.c
	$(CC) $(CFLAGS) -c $< -o $@

example: example.c libpoecal_robot.a
	$(CC) $(CFLAGS) -o $@ example.c libpoecal_robot.a -lm

clean:
	rm -f *.o libpoecal_robot.a example

.PHONY: all clean
