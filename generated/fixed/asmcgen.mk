# asmcgen 0.1.0: Make fragment of this drop (fixed). GENERATED -- DO NOT EDIT.
# Inputs sha256 359209beb504b8456487aff3af83778c0cc717f0674e833542ed2073b2b269bb.
# Regenerate with: asmcgen generate --numeric fixed --controller all --cost generated/COST.md --config parameters.toml
#
# Use from the project's Makefile (GNU make):
#
#   ASMCGEN_DIR := path/to/this/drop      # optional: defaults to the folder of this file
#   include $(ASMCGEN_DIR)/asmcgen.mk
#
# then either build the drop's sources with the project's own rules, adding
# $(ASMCGEN_CFLAGS) $(ASMCGEN_INCLUDES) to their flags, or use the library rules below
# (they compile with $(CC) $(CFLAGS) plus the drop's flags). Link with $(ASMCGEN_LDFLAGS).
# The drop's README ("Integration") says why each flag is there.

ASMCGEN_DIR ?= $(patsubst %/,%,$(dir $(lastword $(MAKEFILE_LIST))))

# the controller library, the optional self-test (golden vectors), the example
ASMCGEN_SOURCES := $(addprefix $(ASMCGEN_DIR)/,asmc_dob.c pid.c pid_ff.c smc.c)
ASMCGEN_SELFTEST_SOURCES := $(addprefix $(ASMCGEN_DIR)/,asmcgen_selftest.c)
ASMCGEN_EXAMPLE_SOURCES := $(addprefix $(ASMCGEN_DIR)/,example_integration.c)
# <name>_params_compute() (retuning at commissioning): double arithmetic, so on a core without
# a double-precision FPU it needs libgcc's software floating point (link with -lgcc)
ASMCGEN_PARAMS_SOURCES := $(addprefix $(ASMCGEN_DIR)/,asmc_dob_params.c pid_ff_params.c pid_params.c smc_params.c)
ASMCGEN_HEADERS := $(wildcard $(ASMCGEN_DIR)/*.h)
ASMCGEN_INCLUDES := -I$(ASMCGEN_DIR)

# -ffunction-sections -fdata-sections: every function and every const table (each
#   controller's golden vectors) in its own section, so that the linker can drop what nothing
#   calls
ASMCGEN_CFLAGS := -ffunction-sections -fdata-sections
# -Wl,--gc-sections: the linker drops the sections nothing references: the self-test and its
#   vectors cost no flash unless a self-test function is called, and calling one keeps only that
#   controller's vectors
ASMCGEN_LDFLAGS := -Wl,--gc-sections
# the warning set the drop is verified clean with (optional)
ASMCGEN_WARNINGS := -std=c99 -Wall -Wextra -Wpedantic -Wconversion -Wshadow -Wdouble-promotion -Werror

# Optional: static libraries of the controllers, of the self-test and of params_compute,
# objects in $(ASMCGEN_BUILD). Link $(ASMCGEN_LIB) (and $(ASMCGEN_SELFTEST_LIB) if the
# self-test is called, $(ASMCGEN_PARAMS_LIB) if params_compute is) after the project's objects.
ASMCGEN_BUILD ?= build/asmcgen
ASMCGEN_OBJECTS := $(patsubst $(ASMCGEN_DIR)/%.c,$(ASMCGEN_BUILD)/%.o,$(ASMCGEN_SOURCES))
ASMCGEN_SELFTEST_OBJECTS := $(patsubst $(ASMCGEN_DIR)/%.c,$(ASMCGEN_BUILD)/%.o,$(ASMCGEN_SELFTEST_SOURCES))
ASMCGEN_PARAMS_OBJECTS := $(patsubst $(ASMCGEN_DIR)/%.c,$(ASMCGEN_BUILD)/%.o,$(ASMCGEN_PARAMS_SOURCES))
ASMCGEN_LIB := $(ASMCGEN_BUILD)/libasmcgen.a
ASMCGEN_SELFTEST_LIB := $(ASMCGEN_BUILD)/libasmcgen_selftest.a
ASMCGEN_PARAMS_LIB := $(ASMCGEN_BUILD)/libasmcgen_params.a

# The rules below leave the project's default goal as it was: included before the project's
# own rules, the fragment's first library would otherwise be what a plain `make` builds.
ASMCGEN_DEFAULT_GOAL := $(.DEFAULT_GOAL)

$(ASMCGEN_BUILD)/%.o: $(ASMCGEN_DIR)/%.c $(ASMCGEN_HEADERS)
	@mkdir -p $(@D)
	$(CC) $(CFLAGS) $(ASMCGEN_CFLAGS) $(ASMCGEN_INCLUDES) -c $< -o $@

$(ASMCGEN_LIB): $(ASMCGEN_OBJECTS)
	$(AR) rcs $@ $^

$(ASMCGEN_SELFTEST_LIB): $(ASMCGEN_SELFTEST_OBJECTS)
	$(AR) rcs $@ $^

$(ASMCGEN_PARAMS_LIB): $(ASMCGEN_PARAMS_OBJECTS)
	$(AR) rcs $@ $^

.DEFAULT_GOAL := $(ASMCGEN_DEFAULT_GOAL)
