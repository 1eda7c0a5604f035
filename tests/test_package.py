import torchrl_sileo


def test_version():
    assert torchrl_sileo.__version__ == "0.1.0"
