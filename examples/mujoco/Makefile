# Builds humanoid_mujoco against libtasktokens (target/release, `cargo build --release -p
# tasktokens-ffi`) and MuJoCo's shared library and headers as the PyPI wheel ships them:
#   make -C examples/mujoco MUJOCO=$(python -c "import mujoco, os; print(os.path.dirname(mujoco.__file__))")
# SANITIZE=1 adds AddressSanitizer and UndefinedBehaviorSanitizer.
MUJOCO ?= $(error set MUJOCO to the folder of the mujoco Python package (it holds libmujoco.so.* and include/))
ROOT := $(abspath $(dir $(lastword $(MAKEFILE_LIST)))/../..)
TT_LIB ?= $(ROOT)/target/release
MUJOCO_SO := $(notdir $(firstword $(wildcard $(MUJOCO)/libmujoco.so.*)))
CC ?= cc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Werror -g
ifeq ($(SANITIZE),1)
CFLAGS += -fsanitize=address,undefined -fno-omit-frame-pointer
LDFLAGS += -fsanitize=address,undefined
endif

humanoid_mujoco: humanoid_mujoco.c $(ROOT)/include/tasktokens.h
	$(CC) $(CFLAGS) -I$(ROOT)/include -I$(MUJOCO)/include $< -o $@ $(LDFLAGS) \
		-L$(TT_LIB) -ltasktokens -Wl,-rpath,$(TT_LIB) \
		-L$(MUJOCO) -l:$(MUJOCO_SO) -Wl,-rpath,$(MUJOCO) -lm

clean:
	rm -f humanoid_mujoco

.PHONY: clean
