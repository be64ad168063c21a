// Bindings of Method 2's FNS (cpp/include/sim3fit/fns.hpp).
#include "bindings.hpp"

void bind_fns(nb::module_&) {}
