// Command-line flags for every model option (model_options.h), for the programs that take
// them (odufinder build/eval/retrain, odufinder-server): the names, help and limits come from
// the option list, so a field added there is a flag everywhere. Header only, over CLI11: the
// program's target links CLI11::CLI11; odu_core itself does not use it.
//
// Flags: --FLAG VALUE for each field (booleans take true/false), --no-... for the booleans
// that default to true, and the field's older alias (--k for --branching). Values are checked
// where the options are used, by ModelOptions::Validate (an INVALID_ARGUMENT naming the field,
// each program's usual error path), not by CLI11.
#pragma once

#include <CLI/CLI.hpp>
#include <map>
#include <string>
#include <type_traits>
#include <vector>

#include "odu/core/model_options.h"

namespace odu::core {

// The flags a ModelOptions was filled from, by option path ("tree.branching"), to tell which
// were given (a retrain changes only those).
using ModelOptionFlags = std::map<std::string, std::vector<CLI::Option*>>;

// Adds the flags to `app`, writing into `options` (whose current values are the defaults shown).
inline ModelOptionFlags AddModelOptionFlags(CLI::App* app, ModelOptions* options) {
  ModelOptionFlags flags;
  ForEachModelOption(*options, [&](const OptionSpec& spec, auto& value) {
    using T = std::decay_t<decltype(value)>;
    std::string names = "--" + std::string(spec.flag);
    if (!spec.alias.empty()) names += ",--" + std::string(spec.alias);
    std::vector<CLI::Option*>& mine = flags[OptionPath(spec)];
    CLI::Option* opt = app->add_option(names, value, std::string(spec.help));
    opt->capture_default_str();
    if constexpr (std::is_same_v<T, int>) {
      if (!spec.choices.empty()) {  // a name or its number
        std::map<std::string, int> by_name;
        const std::vector<std::string_view> choices = OptionChoices(spec);
        for (size_t i = 0; i < choices.size(); ++i) {
          by_name[std::string(choices[i])] = static_cast<int>(i);
        }
        opt->transform(CLI::CheckedTransformer(by_name));
      }
    }
    mine.push_back(opt);
    if constexpr (std::is_same_v<T, bool>) {
      if (!spec.negation_flag.empty()) {
        mine.push_back(app->add_flag("!--" + std::string(spec.negation_flag), value,
                                     "the same as --" + std::string(spec.flag) + " false"));
      }
    }
  });
  return flags;
}

// Whether the flags of option `path` were given on the command line.
inline bool Given(const ModelOptionFlags& flags, const std::string& path) {
  auto it = flags.find(path);
  if (it == flags.end()) return false;
  for (const CLI::Option* o : it->second) {
    if (o->count() > 0) return true;
  }
  return false;
}

}  // namespace odu::core
