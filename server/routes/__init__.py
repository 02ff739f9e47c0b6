"""One APIRouter per resource."""
from server.schemas import Problem


def problem_responses(*statuses: int) -> dict:
    """OpenAPI ``responses`` entries for problem replies."""
    return {s: {"model": Problem, "content": {"application/problem+json": {}}} for s in statuses}
