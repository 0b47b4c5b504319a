from fedvru.proto import tensor_pb2 as _tensor_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class TaskKind(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TASK_KIND_UNSPECIFIED: _ClassVar[TaskKind]
    TASK_KIND_FIT: _ClassVar[TaskKind]
    TASK_KIND_EVALUATE: _ClassVar[TaskKind]

class ClientOptimizer(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    CLIENT_OPTIMIZER_UNSPECIFIED: _ClassVar[ClientOptimizer]
    CLIENT_OPTIMIZER_ADAM: _ClassVar[ClientOptimizer]
    CLIENT_OPTIMIZER_SGD: _ClassVar[ClientOptimizer]
    CLIENT_OPTIMIZER_RMSPROP: _ClassVar[ClientOptimizer]
TASK_KIND_UNSPECIFIED: TaskKind
TASK_KIND_FIT: TaskKind
TASK_KIND_EVALUATE: TaskKind
CLIENT_OPTIMIZER_UNSPECIFIED: ClientOptimizer
CLIENT_OPTIMIZER_ADAM: ClientOptimizer
CLIENT_OPTIMIZER_SGD: ClientOptimizer
CLIENT_OPTIMIZER_RMSPROP: ClientOptimizer

class RegisterRequest(_message.Message):
    __slots__ = ("client_id", "num_train_examples", "num_test_examples", "domain", "supported_encodings")
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    NUM_TRAIN_EXAMPLES_FIELD_NUMBER: _ClassVar[int]
    NUM_TEST_EXAMPLES_FIELD_NUMBER: _ClassVar[int]
    DOMAIN_FIELD_NUMBER: _ClassVar[int]
    SUPPORTED_ENCODINGS_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    num_train_examples: int
    num_test_examples: int
    domain: str
    supported_encodings: _containers.RepeatedScalarFieldContainer[_tensor_pb2.Encoding]
    def __init__(self, client_id: _Optional[str] = ..., num_train_examples: _Optional[int] = ..., num_test_examples: _Optional[int] = ..., domain: _Optional[str] = ..., supported_encodings: _Optional[_Iterable[_Union[_tensor_pb2.Encoding, str]]] = ...) -> None: ...

class RegisterResponse(_message.Message):
    __slots__ = ("client_id", "heartbeat_interval_ms")
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    HEARTBEAT_INTERVAL_MS_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    heartbeat_interval_ms: int
    def __init__(self, client_id: _Optional[str] = ..., heartbeat_interval_ms: _Optional[int] = ...) -> None: ...

class HeartbeatRequest(_message.Message):
    __slots__ = ("client_id",)
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    def __init__(self, client_id: _Optional[str] = ...) -> None: ...

class HeartbeatResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class LeaveRequest(_message.Message):
    __slots__ = ("client_id",)
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    def __init__(self, client_id: _Optional[str] = ...) -> None: ...

class LeaveResponse(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class PullTaskRequest(_message.Message):
    __slots__ = ("client_id", "max_wait_ms")
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    MAX_WAIT_MS_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    max_wait_ms: int
    def __init__(self, client_id: _Optional[str] = ..., max_wait_ms: _Optional[int] = ...) -> None: ...

class RoundConfig(_message.Message):
    __slots__ = ("proximal_mu", "local_epochs", "batch_size", "learning_rate", "update_encoding", "topk_fraction", "update_kind", "client_optimizer", "keep_client_optimizer_state", "topk_error_feedback", "dp_clip_norm", "dp_noise_stddev", "topk_dense_max_values", "proximal_decoupled")
    PROXIMAL_MU_FIELD_NUMBER: _ClassVar[int]
    LOCAL_EPOCHS_FIELD_NUMBER: _ClassVar[int]
    BATCH_SIZE_FIELD_NUMBER: _ClassVar[int]
    LEARNING_RATE_FIELD_NUMBER: _ClassVar[int]
    UPDATE_ENCODING_FIELD_NUMBER: _ClassVar[int]
    TOPK_FRACTION_FIELD_NUMBER: _ClassVar[int]
    UPDATE_KIND_FIELD_NUMBER: _ClassVar[int]
    CLIENT_OPTIMIZER_FIELD_NUMBER: _ClassVar[int]
    KEEP_CLIENT_OPTIMIZER_STATE_FIELD_NUMBER: _ClassVar[int]
    TOPK_ERROR_FEEDBACK_FIELD_NUMBER: _ClassVar[int]
    DP_CLIP_NORM_FIELD_NUMBER: _ClassVar[int]
    DP_NOISE_STDDEV_FIELD_NUMBER: _ClassVar[int]
    TOPK_DENSE_MAX_VALUES_FIELD_NUMBER: _ClassVar[int]
    PROXIMAL_DECOUPLED_FIELD_NUMBER: _ClassVar[int]
    proximal_mu: float
    local_epochs: int
    batch_size: int
    learning_rate: float
    update_encoding: _tensor_pb2.Encoding
    topk_fraction: float
    update_kind: _tensor_pb2.UpdateKind
    client_optimizer: ClientOptimizer
    keep_client_optimizer_state: bool
    topk_error_feedback: bool
    dp_clip_norm: float
    dp_noise_stddev: float
    topk_dense_max_values: int
    proximal_decoupled: bool
    def __init__(self, proximal_mu: _Optional[float] = ..., local_epochs: _Optional[int] = ..., batch_size: _Optional[int] = ..., learning_rate: _Optional[float] = ..., update_encoding: _Optional[_Union[_tensor_pb2.Encoding, str]] = ..., topk_fraction: _Optional[float] = ..., update_kind: _Optional[_Union[_tensor_pb2.UpdateKind, str]] = ..., client_optimizer: _Optional[_Union[ClientOptimizer, str]] = ..., keep_client_optimizer_state: _Optional[bool] = ..., topk_error_feedback: _Optional[bool] = ..., dp_clip_norm: _Optional[float] = ..., dp_noise_stddev: _Optional[float] = ..., topk_dense_max_values: _Optional[int] = ..., proximal_decoupled: _Optional[bool] = ...) -> None: ...

class Task(_message.Message):
    __slots__ = ("task_id", "kind", "round", "model_version", "model_sha256", "config", "deadline_in_ms", "model_payload")
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    MODEL_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_SHA256_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    DEADLINE_IN_MS_FIELD_NUMBER: _ClassVar[int]
    MODEL_PAYLOAD_FIELD_NUMBER: _ClassVar[int]
    task_id: str
    kind: TaskKind
    round: int
    model_version: int
    model_sha256: str
    config: RoundConfig
    deadline_in_ms: int
    model_payload: bytes
    def __init__(self, task_id: _Optional[str] = ..., kind: _Optional[_Union[TaskKind, str]] = ..., round: _Optional[int] = ..., model_version: _Optional[int] = ..., model_sha256: _Optional[str] = ..., config: _Optional[_Union[RoundConfig, _Mapping]] = ..., deadline_in_ms: _Optional[int] = ..., model_payload: _Optional[bytes] = ...) -> None: ...

class PullTaskResponse(_message.Message):
    __slots__ = ("task", "retry_after_ms", "federation_finished")
    TASK_FIELD_NUMBER: _ClassVar[int]
    RETRY_AFTER_MS_FIELD_NUMBER: _ClassVar[int]
    FEDERATION_FINISHED_FIELD_NUMBER: _ClassVar[int]
    task: Task
    retry_after_ms: int
    federation_finished: bool
    def __init__(self, task: _Optional[_Union[Task, _Mapping]] = ..., retry_after_ms: _Optional[int] = ..., federation_finished: _Optional[bool] = ...) -> None: ...

class DownloadModelRequest(_message.Message):
    __slots__ = ("client_id", "version")
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    version: int
    def __init__(self, client_id: _Optional[str] = ..., version: _Optional[int] = ...) -> None: ...

class ModelChunk(_message.Message):
    __slots__ = ("version", "offset", "total_bytes", "data")
    VERSION_FIELD_NUMBER: _ClassVar[int]
    OFFSET_FIELD_NUMBER: _ClassVar[int]
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    version: int
    offset: int
    total_bytes: int
    data: bytes
    def __init__(self, version: _Optional[int] = ..., offset: _Optional[int] = ..., total_bytes: _Optional[int] = ..., data: _Optional[bytes] = ...) -> None: ...

class UpdateHeader(_message.Message):
    __slots__ = ("client_id", "task_id", "total_bytes")
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    TOTAL_BYTES_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    task_id: str
    total_bytes: int
    def __init__(self, client_id: _Optional[str] = ..., task_id: _Optional[str] = ..., total_bytes: _Optional[int] = ...) -> None: ...

class UpdateChunk(_message.Message):
    __slots__ = ("header", "data")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    header: UpdateHeader
    data: bytes
    def __init__(self, header: _Optional[_Union[UpdateHeader, _Mapping]] = ..., data: _Optional[bytes] = ...) -> None: ...

class UploadResponse(_message.Message):
    __slots__ = ("accepted", "detail")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    DETAIL_FIELD_NUMBER: _ClassVar[int]
    accepted: bool
    detail: str
    def __init__(self, accepted: _Optional[bool] = ..., detail: _Optional[str] = ...) -> None: ...

class EvaluationReport(_message.Message):
    __slots__ = ("client_id", "task_id", "round", "num_examples", "ade_m", "fde_m", "loss")
    CLIENT_ID_FIELD_NUMBER: _ClassVar[int]
    TASK_ID_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    NUM_EXAMPLES_FIELD_NUMBER: _ClassVar[int]
    ADE_M_FIELD_NUMBER: _ClassVar[int]
    FDE_M_FIELD_NUMBER: _ClassVar[int]
    LOSS_FIELD_NUMBER: _ClassVar[int]
    client_id: str
    task_id: str
    round: int
    num_examples: int
    ade_m: float
    fde_m: float
    loss: float
    def __init__(self, client_id: _Optional[str] = ..., task_id: _Optional[str] = ..., round: _Optional[int] = ..., num_examples: _Optional[int] = ..., ade_m: _Optional[float] = ..., fde_m: _Optional[float] = ..., loss: _Optional[float] = ...) -> None: ...

class EvaluationAck(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...
