"""Service results as protocol messages: shared by the gRPC servicer and the in-memory fleet.

Both carry the same ``fedvru.v1`` messages to the vehicle code, so a simulated vehicle receives
exactly what a real one does; only the transport differs.
"""

from __future__ import annotations

from fedvru.common.codec import ENCODING_BY_NAME
from fedvru.proto import federation_pb2, tensor_pb2
from fedvru.server.service import PullResult
from fedvru.server.strategy import ClientFitSettings

UPDATE_KIND_OF_NAME = {
    "delta": tensor_pb2.UPDATE_KIND_DELTA,
    "full": tensor_pb2.UPDATE_KIND_FULL,
}
TASK_KIND_OF_NAME = {"fit": federation_pb2.TASK_KIND_FIT, "evaluate": federation_pb2.TASK_KIND_EVALUATE}
CLIENT_OPTIMIZER_OF_NAME = {
    "adam": federation_pb2.CLIENT_OPTIMIZER_ADAM,
    "sgd": federation_pb2.CLIENT_OPTIMIZER_SGD,
    "rmsprop": federation_pb2.CLIENT_OPTIMIZER_RMSPROP,
}


def round_config_message(settings: ClientFitSettings) -> federation_pb2.RoundConfig:
    return federation_pb2.RoundConfig(
        proximal_mu=settings.proximal_mu,
        proximal_decoupled=settings.proximal_mode == "decoupled",
        local_epochs=settings.local_epochs,
        batch_size=settings.batch_size,
        learning_rate=settings.learning_rate,
        update_encoding=ENCODING_BY_NAME[settings.update_encoding],
        topk_fraction=settings.topk_fraction,
        update_kind=UPDATE_KIND_OF_NAME[settings.update_kind],
        client_optimizer=CLIENT_OPTIMIZER_OF_NAME[settings.client_optimizer],
        keep_client_optimizer_state=settings.client_optimizer_state == "keep",
        topk_error_feedback=settings.topk_error_feedback,
        topk_dense_max_values=settings.topk_dense_max_values,
        dp_clip_norm=settings.dp_clip_norm,
        dp_noise_stddev=settings.dp_noise_stddev,
    )


def pull_response(result: PullResult) -> federation_pb2.PullTaskResponse:
    response = federation_pb2.PullTaskResponse(retry_after_ms=int(result.retry_after_s * 1000), federation_finished=result.finished)
    if result.offer is not None:
        offer = result.offer
        response.task.CopyFrom(
            federation_pb2.Task(
                task_id=offer.task.task_id,
                kind=TASK_KIND_OF_NAME[offer.task.kind],
                round=offer.task.round,
                model_version=offer.task.model_version,
                model_sha256=offer.model_sha256,
                config=round_config_message(offer.settings),
                deadline_in_ms=int(offer.deadline_in_s * 1000),
                model_payload=offer.model_payload,
            )
        )
    return response
