/* mut3r's version: the one place it is written (CMakeLists.txt reads it for project()).
   Plain C: included by mut3r_c.h as well as by C++ code. */
#ifndef MUT3R_VERSION_H
#define MUT3R_VERSION_H

#define MUT3R_VERSION_MAJOR 0
#define MUT3R_VERSION_MINOR 1
#define MUT3R_VERSION_PATCH 0
#define MUT3R_VERSION_STRING "0.1.0"

#endif /* MUT3R_VERSION_H */
