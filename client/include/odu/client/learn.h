// Learning an object held in the robot's hand (ODUfinder sec. VI): the robot turns the object
// in front of its camera and captures views, each with a mask of its gripper. Before adding
// them, the library is asked whether the object already has a (partial) model: each view is
// recognized; if any view is accepted as an existing object, every view is added to the object
// that most views were accepted as; otherwise all go to `new_label`. What was decided and done
// is reported per view.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "absl/status/statusor.h"
#include "odu/client/client.h"

namespace odu::client {

struct CapturedView {
  std::string image;     // JPEG/PNG bytes
  std::string mask_png;  // optional gripper mask (non-zero = ignore), image size
};

struct LearnOptions {
  std::string robot_id;
  std::string source = "in-hand";
  // Masks apply to AddView only (Recognize takes none): a textured gripper could make the
  // recognition of a captured view match the gripper's own earlier views.
};

struct LearnedView {
  size_t index = 0;           // into the captured views
  std::string recognized_as;  // accepted label of this view's recognition, or empty
  double confidence = 0;      // of that recognition
  uint64_t view_id = 0;       // the stored view (0 when adding failed)
  bool duplicate = false;
  absl::Status status;  // of the AddView
};

struct LearnReport {
  std::string label;               // where the views went
  bool existing_object = false;    // true: an existing object was extended
  std::string reason;              // one sentence a person can read
  std::vector<LearnedView> views;  // one per captured view
  size_t added() const;
};

// INVALID_ARGUMENT for no views, or an empty `new_label` when no existing object matched.
// A failed Recognize other than FAILED_PRECONDITION (no model yet: nothing can match) fails
// the whole call before anything is added; failed AddViews are reported per view.
absl::StatusOr<LearnReport> LearnObjectInHand(Client& client,
                                              const std::vector<CapturedView>& views,
                                              const std::string& new_label,
                                              const LearnOptions& options = {});

}  // namespace odu::client
