// Bindings of the stereo optimal correction (cpp/include/sim3fit/stereo.hpp).
#include "bindings.hpp"

void bind_stereo(nb::module_&) {}
