# Cross-compilation to arm-linux-gnueabihf with Debian's cross toolchain (g++-arm-linux-gnueabihf), tests run under
# qemu-arm (qemu-user) with the Debian sysroot /usr/arm-linux-gnueabihf:
#   cmake -S . -B build-x -DCMAKE_TOOLCHAIN_FILE=toolchains/arm-linux-gnueabihf.cmake
#   QEMU_CPU=<cpu> ctest --test-dir build-x        # QEMU_CPU picks the emulated CPU
set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR armv7l)
set(CMAKE_C_COMPILER arm-linux-gnueabihf-gcc)
set(CMAKE_CXX_COMPILER arm-linux-gnueabihf-g++)
# GCC notes that the armhf ABI for some std::vector arguments changed in GCC 7.1: not ours.
set(CMAKE_CXX_FLAGS_INIT "-Wno-psabi")
set(MUT3R_SYSROOT /usr/arm-linux-gnueabihf)
set(CMAKE_FIND_ROOT_PATH ${MUT3R_SYSROOT})
# Programs from the host; libraries only from the target (never an x86 library). Headers and
# CMake packages from the target first, then the host's /usr/include: stb, doctest and xsimd
# are header-only and architecture-independent. OpenMP (libgomp) comes with the cross gcc.
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE BOTH)
set(CMAKE_FIND_ROOT_PATH_MODE_PACKAGE BOTH)
set(CMAKE_CROSSCOMPILING_EMULATOR qemu-arm -L ${MUT3R_SYSROOT})
