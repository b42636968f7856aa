# The examples with make and pkg-config, against an installed imitdiff (capi/install.sh PREFIX):
#
#   make -C capi/examples PKG_CONFIG_PATH=$PREFIX/lib/pkgconfig OUT=/tmp/imitdiff-examples
#
# The rpath lets the programs find libimitdiff.so where pkg-config found it, without LD_LIBRARY_PATH.
OUT ?= build
PKG_CONFIG ?= pkg-config
CFLAGS ?= -O2 -Wall -Wextra
CXXFLAGS ?= -O2 -Wall -Wextra
IMITDIFF_CFLAGS := $(shell $(PKG_CONFIG) --cflags imitdiff)
IMITDIFF_LIBS := $(shell $(PKG_CONFIG) --libs imitdiff)
IMITDIFF_LIBDIR := $(shell $(PKG_CONFIG) --variable=libdir imitdiff)
RPATH := -Wl,-rpath,$(IMITDIFF_LIBDIR)

all: $(OUT)/act_c $(OUT)/act_cpp $(OUT)/control_loop

$(OUT)/act_c: act.c sample.h | $(OUT)
	$(CC) -std=c99 $(CFLAGS) $(IMITDIFF_CFLAGS) act.c -o $@ $(IMITDIFF_LIBS) $(RPATH)

$(OUT)/act_cpp: act.cpp sample.h | $(OUT)
	$(CXX) -std=c++20 $(CXXFLAGS) $(IMITDIFF_CFLAGS) act.cpp -o $@ $(IMITDIFF_LIBS) $(RPATH)

$(OUT)/control_loop: control_loop.cpp sample.h | $(OUT)
	$(CXX) -std=c++20 -pthread $(CXXFLAGS) $(IMITDIFF_CFLAGS) control_loop.cpp -o $@ $(IMITDIFF_LIBS) $(RPATH)

$(OUT):
	mkdir -p $@

clean:
	rm -f $(OUT)/act_c $(OUT)/act_cpp $(OUT)/control_loop

.PHONY: all clean
