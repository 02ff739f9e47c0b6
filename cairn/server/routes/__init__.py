"""One APIRouter per resource."""
from cairn.server.schemas import Problem


def problem_responses(*statuses: int) -> dict:
    """OpenAPI ``responses`` entries for problem replies."""
    return {s: {"model": Problem, "content": {"application/problem+json": {}}} for s in statuses}


def get_and_head(router, path: str, **kwargs):
    """Register a GET handler and the same handler for HEAD, each with its own OpenAPI operation id."""
    def register(endpoint):
        router.add_api_route(path, endpoint, methods=["GET"], **kwargs)
        router.add_api_route(path, endpoint, methods=["HEAD"], operation_id=f"head_{endpoint.__name__}", **kwargs)
        return endpoint
    return register
