#pragma once
// Attribute edits through the service (issue 26, EditRequest.attributes): the request checked
// and turned into the new model (Model::with_attributes), nothing synthesized but attributes.

#include <cstddef>
#include <memory>

#include "mps/editing.h"
#include "mps/v1/mps.pb.h"

namespace mps::server {

struct AttributeEditOutcome {
  /// Null when nothing changes (no point selected, or the values already held): no version.
  std::shared_ptr<const Model> model;
  /// Selected points whose values changed.
  std::size_t changed = 0;
};

/// The model after `edit` of `model` (see AttributeEdit in mps.proto). Throws InvalidInput, with
/// `model` unchanged, for a level out of range, a missing or bad selection, an unknown channel,
/// a value count that fits neither rule and a value the channel cannot hold.
AttributeEditOutcome apply_attribute_edit(const Model& model, const v1::AttributeEdit& edit);

}  // namespace mps::server
