#include "attribute_edit.h"

#include <string>
#include <utility>
#include <vector>

#include "logic.h"
#include "mps/attribute_edit.h"
#include "mps/error.h"

namespace mps::server {
namespace {

Vec3 vec_of(const v1::Vector3& v) { return Vec3(v.x(), v.y(), v.z()); }

PointSelection selection_of(const v1::AttributeEdit& edit) {
  PointSelection out;
  switch (edit.selection_case()) {
    case v1::AttributeEdit::kBox:
      if (!edit.box().has_min() || !edit.box().has_max()) {
        throw InvalidInput("the attribute edit's box needs both min and max");
      }
      out.kind = PointSelection::Kind::kRegion;
      out.region.box = {vec_of(edit.box().min()), vec_of(edit.box().max())};
      break;
    case v1::AttributeEdit::kSphere:
      if (!edit.sphere().has_center()) {
        throw InvalidInput("the attribute edit's sphere needs a centre");
      }
      out.kind = PointSelection::Kind::kRegion;
      out.region.shape = EraseRegion::Shape::kSphere;
      out.region.center = vec_of(edit.sphere().center());
      out.region.radius = edit.sphere().radius();
      break;
    case v1::AttributeEdit::kIndices:
      out.indices.assign(edit.indices().indices().begin(), edit.indices().indices().end());
      break;
    case v1::AttributeEdit::SELECTION_NOT_SET:
      throw InvalidInput("the attribute edit names no points: a box, a sphere or indices");
  }
  return out;
}

}  // namespace

AttributeEditOutcome apply_attribute_edit(const Model& model, const v1::AttributeEdit& edit) {
  const int level = edit.has_level() ? checked_level(model, edit.level(), "level")
                                     : model.level_count() - 1;
  const std::string what = "the attribute edit of level " + std::to_string(level);
  if (edit.name().empty()) throw InvalidInput(what + " names no attribute");
  const std::shared_ptr<const std::vector<Vec3>> positions = model.positions_ptr(level);
  const std::vector<Index> indices = selected_points(*positions, selection_of(edit), what);
  // Attributes are read without the level's normals (a lazy finest level keeps them unmade).
  const std::vector<double> values(edit.values().begin(), edit.values().end());
  AttributeValuesChange change =
      set_attribute_values(*model.attributes_ptr(level), edit.name(), indices, values, what);
  AttributeEditOutcome out;
  out.changed = change.changed;
  if (change.changed > 0) {
    out.model =
        std::make_shared<const Model>(model.with_attributes(level, std::move(change.attributes)));
  }
  return out;
}

}  // namespace mps::server
