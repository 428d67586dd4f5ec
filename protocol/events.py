"""Event names of wire protocol version 1 (with its 1.1 additions), in one place for both sides."""

PROTOCOL_VERSION = 1

# Client to engine.
CALL_LEARNING_ENGINE = "CallLearningEngine"
PREDICT = "Predict"
GET_STATUS = "GetStatus"
SAVE_BRAIN = "SaveBrain"
LOAD_BRAIN = "LoadBrain"
RESET_BRAIN = "ResetBrain"
DELETE_BRAIN = "DeleteBrain"
WATCH_DASHBOARD = "WatchDashboard"  # an extension: a second-by-second ReceiveDashboard

# Engine to client.
RECEIVE_PREDICTION = "ReceivePrediction"
RECEIVE_LOSS = "ReceiveLoss"
RECEIVE_LOG = "ReceiveLog"
RECEIVE_ERROR = "ReceiveError"
RECEIVE_STATUS = "ReceiveStatus"
RECEIVE_ENGINE_INFO = "ReceiveEngineInfo"
RECEIVE_DASHBOARD = "ReceiveDashboard"

INBOUND_EVENTS = (
    CALL_LEARNING_ENGINE,
    PREDICT,
    GET_STATUS,
    SAVE_BRAIN,
    LOAD_BRAIN,
    RESET_BRAIN,
    DELETE_BRAIN,
    WATCH_DASHBOARD,
)
