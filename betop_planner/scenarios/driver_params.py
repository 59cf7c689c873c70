"""The driver's tuning constants (distances, decelerations, times), shared by its rule modules."""

OCCUPANCY_MARGIN = 0.3  # [m] lateral clearance added to box half widths
CONFLICT_MARGIN = 0.6  # [m] added to half widths when finding conflict zones
STOP_MARGIN = 0.5  # [m] stop this far before a stop line / zone entry
WINDOW_BEHIND, WINDOW_AHEAD = 60, 160  # [samples] of the path searched for other actors
HARD_DECEL = 4.5  # [m/s^2] braking that defines "cannot stop any more" (committed)
YELLOW_DECEL = 3.0  # [m/s^2] an actor stops at yellow when it can at this deceleration
STOP_SIGN_WAIT = 10  # [steps] standing time required at a stop sign
ORDER_LOCK_DISTANCE = 35.0  # [m] arrival order at a zone is fixed once both are this close
LANE_CHANGE_TIME = 3.0  # [s] duration of a lane change blend at speed
MIN_BLEND_DISTANCE = 20.0  # [m] keeps the heading change of a lane-width blend under ~20 deg (trackable by nuPlan's LQR)
PASS_WAIT_GAP = 12.0  # [m] where an actor waits behind a standing obstacle (or its lane end) to have room to swerve
PASS_RETURN_GAP = 3.0  # [m] clearance past the obstacle before returning to the lane
PASS_RETURN_HEADWAY = 1.5  # [s] extra return gap per m/s of a moving passed actor
SIGNAL_DISTANCE = 40.0  # [m] polite followers react to a signalling actor this close behind it
PREDICTION_STEP = 0.5  # [s] time grid of the gap checks
IMPATIENCE_TIME = 12.0  # [s] waiting this long shrinks the accepted lane-change gap to its floor
IMPATIENCE_FLOOR = 0.4
EXTERNAL_WAIT_SPEED = 1.0  # [m/s] an externally driven actor (the simulated ego) slower than this before a zone waits there
EXTERNAL_WAIT_DISTANCE = 15.0  # [m] ... when its front is at most this far before the zone
