// Bindings of the cost, the LM and the end-to-end fits (cpp/include/sim3fit/fit.hpp).
#include "bindings.hpp"

void bind_fit(nb::module_&) {}
