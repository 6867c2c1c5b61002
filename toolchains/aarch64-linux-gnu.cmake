# Cross-compilation to aarch64-linux-gnu with Debian's cross toolchain (g++-aarch64-linux-gnu), tests run under
# qemu-aarch64 (qemu-user) with the Debian sysroot /usr/aarch64-linux-gnu:
#   cmake -S . -B build-x -DCMAKE_TOOLCHAIN_FILE=toolchains/aarch64-linux-gnu.cmake
#   QEMU_CPU=<cpu> ctest --test-dir build-x        # QEMU_CPU picks the emulated CPU
set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR aarch64)
set(CMAKE_C_COMPILER aarch64-linux-gnu-gcc)
set(CMAKE_CXX_COMPILER aarch64-linux-gnu-g++)
set(MUT3R_SYSROOT /usr/aarch64-linux-gnu)
set(CMAKE_FIND_ROOT_PATH ${MUT3R_SYSROOT})
# Programs from the host; libraries only from the target (never an x86 library). Headers and
# CMake packages from the target first, then the host's /usr/include: stb, doctest and xsimd
# are header-only and architecture-independent. OpenMP (libgomp) comes with the cross gcc.
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE BOTH)
set(CMAKE_FIND_ROOT_PATH_MODE_PACKAGE BOTH)
set(CMAKE_CROSSCOMPILING_EMULATOR qemu-aarch64 -L ${MUT3R_SYSROOT})
